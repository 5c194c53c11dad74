"""The viser web app over a :class:`app.session.Session` (``membrane app``).

- :mod:`.app`: :class:`MembraneApp`, assembled from :mod:`.scene`, :mod:`.timeline`,
  :mod:`.plots` and :mod:`.panel`;
- :mod:`.serve`: :func:`serve`, the server with the app on it;
- :mod:`.patches`: what the app adds to viser's message handling (the one place that reaches
  into viser's internals);
- :mod:`.drawing`: colours and geometry helpers.
"""

from .app import MembraneApp
from .patches import guard_gui_messages, quiet_malformed_frames, refuse_gui_value
from .serve import serve

__all__ = ["MembraneApp", "serve", "refuse_gui_value", "guard_gui_messages", "quiet_malformed_frames"]
