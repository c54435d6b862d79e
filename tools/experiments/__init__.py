"""Experiments run offline: the paper's simulation (`taskpref simulate`)."""
