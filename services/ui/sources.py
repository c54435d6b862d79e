"""The page's person: the capture's `WebActions` and the dialogue's `WebAnswerer`.

Both belong to their services (services/capture/web.py, services/dialogue/answerers.py):
the page hands them its presses and reads back what it shows (`Teaching`, teaching.py),
and neither calls the page. Named here for the page's process that builds them.
"""

from taskpref.services.capture import Press, WebActions
from taskpref.services.dialogue import WebAnswerer

__all__ = ["Press", "WebActions", "WebAnswerer"]
