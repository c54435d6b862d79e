"""The task and virtual-user files: TOML, decoded and validated with msgspec.

    schemas/task_file.py    the task file (its format documented there): load_task, parse_task
    schemas/user_file.py    the virtual-user and recorded-user files: load_user, load_users,
                            parse_user
    schemas/file_errors.py  where a file is wrong: one FileFormatError naming the file, the
                            field (a JSON-path-like location) and what was expected, e.g.

    deploy/users/deli.toml: $.steps[1].p: Expected `float` <= 1.0, got 1.5

The names below are the face of the three, and where the shipped files are.
"""

from taskpref.schemas.shipped import DEPLOY_DIR, default_task_path, default_user_paths

from .file_errors import FileFormatError
from .task_file import TaskFile, load_task, parse_task
from .user_file import RecordedUserFile, UserFile, load_user, load_users, parse_user

__all__ = [
    "FileFormatError",
    "load_task",
    "load_user",
    "load_users",
    "parse_task",
    "parse_user",
    "DEPLOY_DIR",
    "default_task_path",
    "default_user_paths",
    "TaskFile",
    "UserFile",
    "RecordedUserFile",
]
