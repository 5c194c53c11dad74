"""The panel's export housekeeping (app/viewer/panel.py)."""


def test_old_exports_are_pruned_to_the_newest(tmp_path):
    """The app keeps the newest exports of a recording and removes the older ones it made;
    folders it did not make are never touched."""
    import os

    from app.viewer.panel import prune_exports

    made = []
    for i in range(8):
        p = tmp_path / f"rec-20260101-00000{i}"
        p.mkdir()
        (p / "index.html").write_text("x")
        os.utime(p, (1000 + i, 1000 + i))
        made.append(p)
    (tmp_path / "rec-mine").mkdir()                         # not an export's name
    (tmp_path / "rec-20260101-000009").mkdir()               # no index.html: not an export
    assert prune_exports(tmp_path, "rec", keep=5) == 3
    assert [p.exists() for p in made] == [False] * 3 + [True] * 5
    assert (tmp_path / "rec-mine").exists() and (tmp_path / "rec-20260101-000009").exists()
