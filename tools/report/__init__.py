"""Results written atomically, progress bars, and the statistics and tables of the reports."""
