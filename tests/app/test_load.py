"""The app's websocket load generator (app/load.py) against a live app."""

import pytest

from .viewer.test_app import _wait, _ws_client_works, app_server  # noqa: F401 - app_server is a fixture

pytestmark = pytest.mark.slow       # a server and clients: a minute


def test_many_clients_scrubbing_and_changing_the_model(app_server):  # noqa: F811 - the fixture
    """A short load: 6 websocket clients scrub at 10 Hz and change the model for 8 s; none is dropped,
    frames are drawn, and a new client still gets the state (benchmarks/app_load.py runs 20 for 60 s)."""
    from app.load import run_load

    url, app = app_server
    port = int(url.rsplit(":", 1)[1])
    report = run_load(app, port, clients=6, seconds=8.0)
    assert report.disconnected == 0, report.summary()
    assert report.requests > 50 and report.drawn > 10 and report.model_changes >= 3, report.summary()
    assert _ws_client_works(url.replace("http", "ws"))
    _wait(lambda: not app.s.busy, timeout=60, what="the last model change")
