"""The files taskpref ships: tasks, virtual and recorded users, Zenoh configurations and
systemd units, installed as this package's data (`taskpref.schemas.shipped` finds them)."""
