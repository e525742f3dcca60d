# L_align target table (objectives/ablations.py): the paper's scatter control
name: scatter
