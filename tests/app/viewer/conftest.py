"""An app without a browser (as an export draws one) over a synthetic tracks file, for the tests of
the scene and the timeline: what is sent to the scene can be read back from its handles."""

import pytest

from ..._cli_data import write_synthetic_tracks


@pytest.fixture(scope="package")
def tracks_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("viewer") / "tracks.npz"
    write_synthetic_tracks(path, F=150, n=20, seed=3)
    return path


@pytest.fixture(scope="package")
def headless_app(tracks_file):
    import viser

    from app.session import Selection, Session
    from app.viewer import MembraneApp
    from estimator import ModelParams

    session = Session(tracks_file, ModelParams(M=1, N=1, frequency="fixed"), Selection(n_measurement=14),
                      log=lambda *a: None)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = MembraneApp(server, session, scene_images=False, headless=True)
    yield app
    app.close()
    server.stop()
