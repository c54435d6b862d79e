"""The person's touchscreen page: teaching the robot by pressing buttons (`taskpref ui`)."""
