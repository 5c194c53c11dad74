"""A tracked session of the short recording per test module (tracking it is the slow part; the
modules change its model, so each gets its own)."""

import pytest

from app.session import Selection, Session


@pytest.fixture(scope="module")
def session(short_recording):
    return Session(short_recording, selection=Selection(n_measurement=24), log=lambda *a: None)
