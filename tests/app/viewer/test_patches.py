"""What the app adds to viser's message handling (app/viewer/patches.py): a GUI value that does not
fit its widget is refused with its reason, and malformed websocket frames are one rate-limited line."""

import time

from .test_app import _free_port, _ws_client_works


def test_refusals_name_the_control_and_the_problem():
    from types import SimpleNamespace

    from app.viewer.patches import refuse_gui_value

    def h(value, **kw):
        return SimpleNamespace(label="Seed", _impl=SimpleNamespace(value=value, is_button=False), **kw)

    assert refuse_gui_value(h(0, min=0, max=10), {"value": 5}) is None
    assert "outside [0, 10]" in refuse_gui_value(h(0, min=0, max=10), {"value": 11})
    assert "not a usable number" in refuse_gui_value(h(0.0), {"value": float("nan")})
    assert "expected a number" in refuse_gui_value(h(0), {"value": "1"})
    assert "not one of" in refuse_gui_value(h("a", options=("a", "b")), {"value": "c"})
    assert "only its value" in refuse_gui_value(h(0), {"value": 1, "disabled": True})
    assert "true or false" in refuse_gui_value(h(False), {"value": 1})


def test_malformed_frames_are_one_line_each_and_rate_limited(caplog):
    """A client sending frames viser cannot read: the server logs one line (no traceback), at
    most one a second, and counts the rest; the server keeps serving."""
    import logging

    import viser
    from websockets.sync.client import connect

    from app.viewer.patches import quiet_malformed_frames

    port = _free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    quiet_malformed_frames()
    try:
        time.sleep(0.3)
        for _ in range(6):
            try:
                with connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                             open_timeout=5) as ws:
                    ws.send(b"\xc1 not msgpack")
                    time.sleep(0.1)
            except Exception:  # noqa: BLE001 - the server drops the client, as it should
                pass
        time.sleep(1.2)
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], open_timeout=5) as ws:
            ws.send(b"\xc1 again")                             # after a second: reported, with the count
            time.sleep(0.3)
        assert _ws_client_works(f"ws://127.0.0.1:{port}")
    finally:
        server.stop()
    records = [r for r in caplog.records if r.name == "websockets.server"]
    lines = [r.getMessage() for r in records if "could not be read" in r.getMessage()]
    assert not any(r.exc_info for r in records) and 1 <= len(lines) <= 3, lines
    assert len(lines) < 7 and "more since the last such line" in lines[-1]
    assert logging.getLogger("websockets.server").filters.count(quiet_malformed_frames()) == 1
