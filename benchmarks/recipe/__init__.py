"""The parts of bench_training_recipe.py: the rows it can train (rows.py, data), the
pseudo-depth copies with a real rig's errors it trains them on (degrade.py), how a trained row
is scored (score.py) and the tables and paired statistics it prints (report.py)."""
