"""``companion report``: the paper's figures and a summary from one tlog (see cli.py)."""
