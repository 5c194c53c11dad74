"""``serve`` (app/viewer/serve.py): the app on a server at the port asked for, its Export wired to
app.export.export_playback, the port moved (and said) when taken."""

from app.export import export_playback
from app.viewer import serve
from benchmarks.browser_probes import free_port as _free_port


def test_serve_starts_the_app_with_its_export_and_says_where(tracks_file, tmp_path):
    said = []
    port = _free_port()
    server, app = serve(tracks_file, port=port, block=False, log=said.append, export_root=tmp_path)
    try:
        assert server.get_port() == port and app.exporter is export_playback
        assert app.s.n_markers == 20 and str(app.export_root) == str(tmp_path)
        assert any(f"http://127.0.0.1:{port}" in line for line in said)
        said.clear()
        server2, app2 = serve(tracks_file, port=port, block=False, log=said.append)     # the port is taken
        try:
            assert server2.get_port() != port and any("was taken" in line for line in said)
        finally:
            app2.close()
            server2.stop()
    finally:
        app.close()
        server.stop()
