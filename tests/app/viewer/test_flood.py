"""The app under a flood (issue 43): a client's changes run latest-wins, the change of a client
that has left is not run, integer controls refuse fractions, a model change during Fit is refused
with a word, and a second client's frames keep coming while another floods."""

import threading
import time
from types import SimpleNamespace

import msgspec
import numpy as np
import pytest
import viser
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.viewer.patches import guard_gui_messages, latest_wins, refuse_gui_value
from benchmarks.app_flood import _decode, _update, ask_frames, open_client
from benchmarks.browser_probes import free_port

from .test_app import _wait, _ws_client_works, app_server  # noqa: F401 - the app fixture


def test_integer_controls_refuse_fractions():
    """viser casts what a client sends to the control's type: int(0.5) is 0. A fraction sent to
    an integer control is refused instead, naming the control; whole floats (2.0) are taken."""
    h = SimpleNamespace(label="N (angular order)", min=0, max=12, _impl=SimpleNamespace(value=1, is_button=False))
    why = refuse_gui_value(h, {"value": 0.5})
    assert why is not None and "N (angular order)" in why and "whole number" in why
    assert refuse_gui_value(h, {"value": 2.0}) is None and refuse_gui_value(h, {"value": 3}) is None
    f = SimpleNamespace(label="mu", min=50.0, max=5000.0, _impl=SimpleNamespace(value=100.0, is_button=False))
    assert refuse_gui_value(f, {"value": 150.5}) is None


@pytest.fixture
def guarded_server():
    port = free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    guard = guard_gui_messages(server)
    yield server, guard, f"ws://127.0.0.1:{port}"
    server.stop()


def _connected(server, n: int) -> None:
    _wait(lambda: len(server.get_clients()) >= n, timeout=10, what=f"{n} client(s) connected")


def test_a_flood_of_changes_runs_latest_wins_one_at_a_time(guarded_server):
    """200 values sent as fast as the socket takes them to a control whose callback takes 50 ms
    (viser would run all 200, 32 at a time): the callback runs on few of them, never two at once,
    and its last run sees the last value sent."""
    server, guard, url = guarded_server
    a = server.gui.add_number("a", initial_value=0, min=0, max=1000, step=1)
    b = server.gui.add_number("b", initial_value=0, min=0, max=1000, step=1)
    runs, active, overlap = [], [0], []
    lock = threading.Lock()

    def slow(event):
        with lock:
            active[0] += 1
            overlap.append(active[0])
        time.sleep(0.05)
        runs.append((int(a.value), int(b.value)))
        with lock:
            active[0] -= 1

    latest_wins(server, a, slow, group="model")
    latest_wins(server, b, slow, group="model")
    with open_client(url) as ws:
        _connected(server, 1)
        for i in range(1, 201):
            ws.send(_update((a if i % 2 else b)._impl.uuid, i))
        _wait(lambda: runs and runs[-1] == (199, 200) and active[0] == 0, timeout=20,
              what=lambda: f"the last values to be run (runs {runs[-3:]})")
        time.sleep(0.3)
    assert len(runs) < 60, f"{len(runs)} runs for 200 changes: not coalesced"
    assert max(overlap) == 1, "two runs of one group at once"
    assert runs[-1] == (199, 200)


def test_the_change_of_a_client_that_left_is_not_run(guarded_server):
    """A client changes a control while the group's callback is busy, then leaves: its change is
    not run, and the app is told (it shows the model again)."""
    server, guard, url = guarded_server
    h = server.gui.add_number("n", initial_value=0, min=0, max=100, step=1)
    ran, dropped = [], []
    started = threading.Event()

    def slow(event):
        ran.append(int(h.value))
        started.set()
        time.sleep(0.6)

    guard.on_dropped = dropped.append
    latest_wins(server, h, slow, group="model")
    with open_client(url) as stayer:
        with open_client(url) as leaver:
            _connected(server, 2)
            stayer.send(_update(h._impl.uuid, 1))
            assert started.wait(5)
            leaver.send(_update(h._impl.uuid, 2))
            time.sleep(0.1)
        time.sleep(1.5)
        assert ran == [1] and dropped == ["model"] and guard.dropped == 1
        stayer.send(_update(h._impl.uuid, 3))                      # the group keeps working
        _wait(lambda: ran[-1:] == [3], timeout=5, what="the next change to run")


def test_a_server_side_assignment_runs_its_callback_inline(guarded_server):
    """What the app relies on: a value set by the server (the panel following a fit) runs its
    callback before the assignment returns, as viser does, latest-wins or not."""
    server, _, _ = guarded_server
    h = server.gui.add_slider("s", min=0.0, max=1.0, step=0.01, initial_value=0.0)
    seen = []
    latest_wins(server, h, lambda e: seen.append(h.value))
    h.value = 0.5
    assert seen == [0.5]


@pytest.mark.slow
def test_a_flood_delays_neither_another_clients_frames_nor_outlives_its_client(short_recording, tmp_path):
    """180 model changes a second from client A for 4 s (in a process of its own): client B's
    frame requests are all answered, during the flood and after it; once A has left the server
    does no more of A's work, B's last frame stays, and the panel shows the model that runs.
    (The delays themselves are benchmarks/app_flood.py's.)"""
    import multiprocessing

    from app.viewer import serve
    from benchmarks.app_flood import _flood_process

    port = free_port()
    server, app = serve(short_recording, port=port, block=False, log=lambda *x: None, export_root=tmp_path)
    url = f"ws://127.0.0.1:{port}"
    try:
        _wait(lambda: not app.s.busy, what="the first run")
        done, log = threading.Event(), []
        b = threading.Thread(target=ask_frames, args=(url, app),
                             kwargs=dict(until=done, after_s=3.0, every_s=0.4, log=log))
        b.start()
        uuids = {k: h._impl.uuid for k, h in dict(mu=app.g_mu, d=app.g_damping, sigma_v=app.g_sigma_v_mm, N=app.g_N,
                                                    seed=app.g_seed, frame=app.g_frame).items()}
        ctx = multiprocessing.get_context("spawn")
        q = ctx.Queue()
        p = ctx.Process(target=_flood_process, args=(q, url, uuids, app.s.n_frames), kwargs=dict(rate=180, seconds=4))
        p.start()
        sent = q.get(timeout=60)
        p.join()
        done.set()
        _wait(lambda: not app.s.busy, timeout=10, what="the server to finish A's last change")
        gen = app.s.generation
        b.join()
        assert app.s.generation == gen, "the server kept running A's changes after A left"
        assert sent["sent"] > 500
        assert log and all(d is not None for _, d, _ in log), f"B's frames unanswered: {log}"
        assert app.frame == app.g_frame.value
        model, selection = app.panel_model()
        assert model.mu == pytest.approx(app.s.model.mu) and model.N == app.s.model.N
        assert selection.seed == app.s.selection.seed
    finally:
        server.stop()


@pytest.mark.slow
def test_a_model_change_during_fit_is_refused_with_a_word(short_recording, tmp_path):
    """A client changes N while Fit runs: the change is refused with a notification saying why,
    the panel shows the model again, and when the fit ends the panel shows the fitted model (not
    a change nobody was told about)."""
    from app.viewer import serve

    port = free_port()
    server, app = serve(short_recording, port=port, block=False, log=lambda *x: None, export_root=tmp_path)
    try:
        _wait(lambda: not app.s.busy, what="the first run")
        n0 = app.s.model.N
        got = []
        with open_client(f"ws://127.0.0.1:{port}") as ws:
            _connected(server, 1)
            app._on_fit(SimpleNamespace(client=None))
            assert app._fitting
            ws.send(_update(app.g_N._impl.uuid, n0 + 1))
            t0 = time.time()
            while time.time() - t0 < 5 and not any("Fit running" in str(m) for m in got):
                try:
                    raw = ws.recv(timeout=0.3)
                except TimeoutError:
                    continue
                got.extend(_decode(raw))
            assert any("Notification" in str(m.get("type")) and "cannot be changed while Fit runs" in str(m)
                       for m in got), "no word of the refusal"
            assert app.g_N.value == n0
            _wait(lambda: not app._fitting and not app.s.busy, timeout=180, what="the fit to end")
        assert app.s.model.N == n0 and app.g_N.value == n0
        model, _ = app.panel_model()
        assert model.mu == pytest.approx(app.s.model.mu, rel=1e-9, abs=1e-9) or app.g_mu.value in (app.g_mu.min,
                                                                                                   app.g_mu.max)
    finally:
        server.stop()


_VALUES = st.one_of(st.integers(-2**63, 2**64 - 1), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
                    st.booleans(), st.none(), st.lists(st.integers(-5, 5), max_size=4))


@pytest.mark.slow
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(stream=st.lists(st.tuples(st.integers(0, 13), _VALUES), min_size=1, max_size=40))
def test_any_message_stream_leaves_the_app_serving_with_valid_values(app_server, stream):  # noqa: F811
    """Hypothesis over the app's message stream: any sequence of updates of its model widgets, with
    values of any type and size, leaves every widget's value acceptable to its own widget, the
    panel describing the model that runs once the app is idle, and new clients served."""
    url, app = app_server
    ws_url = url.replace("http", "ws")
    widgets = app._model_widgets()
    with open_client(ws_url) as ws:
        for i, v in stream:
            ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": widgets[i]._impl.uuid,
                                            "updates": {"value": v}}))
        time.sleep(0.3)
    _wait(lambda: not app.s.busy, timeout=60, what="the app to be idle")
    time.sleep(0.3)
    _wait(lambda: not app.s.busy, timeout=60, what="the app to be idle")
    for h in widgets:
        assert refuse_gui_value(h, {"value": h.value}) is None, (h.label, h.value)
    try:
        model, sel = app.panel_model()
        app.s.validate(model, sel)
        valid = True
    except ValueError:
        valid = False
    if valid:
        p = app.s.model
        assert (model.M, model.N, model.n_tp, model.n_te, sel.seed) == (p.M, p.N, p.n_tp, p.n_te, app.s.selection.seed)
        assert all(np.isclose(getattr(model, k), getattr(p, k), rtol=1e-9) for k in ("sigma_w", "sigma_v_mm"))
    assert _ws_client_works(ws_url)
