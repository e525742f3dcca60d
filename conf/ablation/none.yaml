# L_align target table (objectives/ablations.py): the real direction words
name: none
