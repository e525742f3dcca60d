# L_align target table (objectives/ablations.py): the paper's shuffle control
name: shuffle
