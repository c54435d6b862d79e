"""Recordings: reading, recovering, replaying, learning again, exporting tables; the
messages' JSON Schemas."""
