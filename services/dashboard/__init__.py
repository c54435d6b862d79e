"""The live Rerun dashboard of a robot's sessions (also offline, from a recording)."""
