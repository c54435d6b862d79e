"""Studies: participants, conditions and their counterbalanced orders, progress, plots."""
