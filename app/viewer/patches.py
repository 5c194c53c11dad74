"""What the app adds to viser's message handling, in one place (the only code that reaches
into viser's internals: its GUI update handler and its websocket log).

- :func:`refuse_gui_value`: a GUI value a client sends that does not fit its widget (a
  hostile or broken client) is refused before any callback sees it;
- :func:`guard_gui_messages`: installs that check on a server's GUI-update handler, and tells
  the client what was refused; updates from a client that has left are dropped;
- :func:`latest_wins`: a widget's callback run latest-wins in its group (a flood of changes
  costs one run at a time, the newest; the change of a client that has left is not run);
- :func:`quiet_malformed_frames`: a malformed websocket frame is one log line per second, not
  a traceback per frame;
- :func:`reported`: a GUI callback whose exceptions become the sender's notification;
- :func:`widget_id`: the id viser's messages name a GUI widget by (for clients driven by scripts).
"""

from __future__ import annotations

import logging
import math
import threading
import time
import weakref
from types import SimpleNamespace

import numpy as np
import viser


def refuse_gui_value(handle, updates: dict) -> str | None:
    """Why a client's update of a GUI element is refused (None: it is acceptable).

    Checked before viser applies or broadcasts it: one value that cannot be serialised (an
    integer beyond 64 bits) or is not of the element's type would otherwise poison the shared
    state for every client. Only ``value`` may be updated; it must have the element's type,
    be finite, lie within the element's bounds and, for a dropdown, be one of its options.
    """
    label = getattr(handle, "label", None) or "a control"
    if set(updates) != {"value"}:
        return f"{label}: only its value can be changed, got {sorted(map(str, updates))}"
    v, current = updates["value"], handle._impl.value
    if isinstance(current, bool) or getattr(handle._impl, "is_button", False):
        return None if isinstance(v, bool) else f"{label}: expected true or false, got {v!r:.40}"
    if isinstance(current, (int, float)):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f"{label}: expected a number, got {v!r:.40}"
        if not math.isfinite(v) or abs(v) > 1e15:
            return f"{label}: {v!r:.40} is not a usable number"
        if isinstance(current, int) and not float(v).is_integer():
            return f"{label}: {v!r:.40} is not a whole number"
        lo, hi = getattr(handle, "min", None), getattr(handle, "max", None)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            return f"{label}: {v:g} is outside [{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
        return None
    if isinstance(current, str):
        if not isinstance(v, str) or len(v) > 10_000:
            return f"{label}: expected a short text, got {type(v).__name__}"
        options = getattr(handle, "options", None)
        if options is not None and v not in options:
            return f"{label}: {v!r:.40} is not one of {list(options)}"
        return None
    if isinstance(current, tuple):
        ok = isinstance(v, (list, tuple)) and len(v) == len(current) and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and abs(x) < 1e15 for x in v)
        return None if ok else f"{label}: expected {len(current)} finite numbers"
    return f"{label}: cannot be changed from a browser"


class GuiGuard:
    """The app's hold on one server's GUI updates (made by :func:`guard_gui_messages`).

    Latest wins, by group: each client update of a widget registered with :meth:`latest_wins`
    (its callback is called once viser has applied the value) is counted; the callback then runs
    at most once at a time per group, again while newer updates arrived during its run, and not
    for those it overtook (a callback reads the widgets' current values, which hold the newest
    change). The change of a client that left before its turn is not run; ``on_dropped(group)``
    is told instead (the panel shows the model again). Callbacks a server-side assignment
    triggers run inline, as viser runs them.
    """

    def __init__(self, server: viser.ViserServer):
        self.server = server
        self._lock = threading.Lock()
        self._stamp: dict[str, int] = {}             # group -> newest client update
        self._by: dict[str, tuple] = {}              # group -> (client id, handle) of that update
        self._ran: dict[str, int] = {}               # group -> the stamp its callback last ran on
        self._running: set[str] = set()
        self.on_dropped = None
        self.dropped = 0                             # changes not run: their client had left

    def latest_wins(self, handle, fn, group: str | None = None) -> None:
        """Register ``fn`` as ``handle``'s update callback, run latest-wins within ``group``
        (default: the widget alone)."""
        group = group or widget_id(handle)

        def callback(event):
            if getattr(event, "client_id", None) is None:
                return fn(event)                       # set by the server: inline, as viser does
            with self._lock:
                self._stamp[group] = self._stamp.get(group, 0) + 1
                self._by[group] = (event.client_id, event.target)
                if group in self._running:
                    return                             # the run in progress takes the newest
                self._running.add(group)
            try:
                while True:
                    with self._lock:
                        newest = self._stamp.get(group, 0)
                        if newest <= self._ran.get(group, 0):
                            self._running.discard(group)
                            return
                        self._ran[group] = newest
                        client_id, target = self._by[group]
                    client = self.server.get_clients().get(client_id)
                    if client is None:                 # its client left before its turn
                        self.dropped += 1
                        if self.on_dropped is not None:
                            self.on_dropped(group)
                        continue
                    fn(SimpleNamespace(client=client, client_id=client_id, target=target))
            except BaseException:
                with self._lock:
                    self._running.discard(group)
                raise

        handle.on_update(callback)


_GUARDS: "weakref.WeakKeyDictionary[viser.ViserServer, GuiGuard]" = weakref.WeakKeyDictionary()


def gui_guard(server: viser.ViserServer) -> GuiGuard | None:
    """The server's :class:`GuiGuard` (None: its GUI updates are not guarded)."""
    return _GUARDS.get(server)


def latest_wins(server: viser.ViserServer, handle, fn, group: str | None = None) -> None:
    """``handle.on_update(fn)``, latest-wins in ``group`` when the server's GUI updates are
    guarded (:class:`GuiGuard`); a plain callback otherwise (a server no client drives)."""
    guard = _GUARDS.get(server)
    if guard is None:
        handle.on_update(fn)
    else:
        guard.latest_wins(handle, fn, group)


def guard_gui_messages(server: viser.ViserServer) -> GuiGuard:
    """Put :func:`refuse_gui_value` in front of viser's handling of the clients' GUI updates:
    a refused update is dropped and its sender told why (a notification); an exception while
    applying one is reported to that client too; an update from a client that has left (still
    queued when it went) is dropped. Every other client is unaffected. Returns the server's
    :class:`GuiGuard` (the same one when called again)."""
    from viser import _messages

    if server in _GUARDS:
        return _GUARDS[server]
    gui = server.gui
    handlers = gui._websock_interface._incoming_handlers.get(_messages.GuiUpdateMessage, [])
    original = gui._handle_gui_updates
    guard = GuiGuard(server)

    def tell(client_id, title: str, body: str) -> None:
        client = server.get_clients().get(client_id)
        if client is not None:
            try:
                client.add_notification(title, body, color="red", auto_close_seconds=8.0)
            except Exception:  # noqa: BLE001 - a client gone while we tell it: nothing to do
                pass

    async def guarded(client_id, message) -> None:
        handle = gui._gui_input_handle_from_uuid.get(getattr(message, "uuid", None))
        if handle is None:
            return                                   # unknown element: ignored, as viser does
        if client_id not in server.get_clients():
            return          # it left (or never sent its camera: viser runs no callback of it either)
        try:
            why = refuse_gui_value(handle, dict(message.updates))
        except Exception as e:  # noqa: BLE001 - a malformed message is refused, never raised
            why = f"malformed update ({type(e).__name__})"
        if why is not None:
            tell(client_id, "Value refused", why)
            return
        try:
            await original(client_id, message)
        except Exception as e:  # noqa: BLE001 - reported to the client that sent it
            tell(client_id, "Update failed", f"{type(e).__name__}: {e}")

    for i, cb in enumerate(handlers):
        if cb == original:
            handlers[i] = guarded
            _GUARDS[server] = guard
            return guard
    raise RuntimeError("viser's GUI update handler was not found: the app cannot guard its controls")


class OneLineHandlerErrors(logging.Filter):
    """websockets logs "connection handler failed" with a full traceback when viser cannot read a
    client's frame (the client is dropped, correctly): one line instead, and at most one per
    ``every_s`` with a count of those left out, so a client cannot flood the server's log."""

    def __init__(self, every_s: float = 1.0):
        super().__init__()
        self.every_s, self.last, self.suppressed = every_s, -np.inf, 0
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        if not (record.exc_info and record.exc_info[1] is not None and "connection handler failed" in record.msg):
            return True
        with self._lock:
            now = time.monotonic()
            if now - self.last < self.every_s:
                self.suppressed += 1
                return False
            e = record.exc_info[1]
            more = f" ({self.suppressed} more since the last such line)" if self.suppressed else ""
            self.last, self.suppressed = now, 0
        record.msg = (f"a client's message could not be read ({type(e).__name__}: {str(e)[:160]}); that client was "
                      f"dropped{more}")
        record.args, record.exc_info, record.exc_text = (), None, None
        return True


def quiet_malformed_frames(every_s: float = 1.0) -> OneLineHandlerErrors:
    """Put :class:`OneLineHandlerErrors` on the websockets server's logger (once)."""
    logger = logging.getLogger("websockets.server")
    for f in logger.filters:
        if isinstance(f, OneLineHandlerErrors):
            return f
    f = OneLineHandlerErrors(every_s)
    logger.addFilter(f)
    return f


def reported(app, fn):
    """A GUI callback whose exceptions become a notification to the client that caused them
    (or to every client, for a change made by the server), never a traceback in the log."""
    def callback(event):
        try:
            return fn(event)
        except Exception as e:  # noqa: BLE001 - any failure is the sender's notification
            client = getattr(event, "client", None)
            targets = [client] if client is not None else list(app.server.get_clients().values())
            for c in targets:
                try:
                    c.add_notification("Action failed", f"{type(e).__name__}: {e}", color="red",
                                       auto_close_seconds=10.0)
                except Exception:  # noqa: BLE001 - a client gone meanwhile
                    pass
    return callback


def widget_id(handle) -> str:
    """The id by which viser's websocket messages name the GUI widget of ``handle``."""
    return handle._impl.uuid
