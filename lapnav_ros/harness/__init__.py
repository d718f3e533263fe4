"""``lapnav run-bag``: the in-process pipeline (offline.py) and the live node graph (live.py) over one bag,
evaluated by the same code (lapnav.evaluation) and written by the same writer (outputs.py)."""
