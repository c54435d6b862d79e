"""The recorder: every channel message of one robot into an MCAP file (`taskpref record`)."""
