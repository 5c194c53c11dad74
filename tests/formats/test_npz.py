"""Checked reads and atomic writes of .npz files."""

import os

import numpy as np
import pytest

from formats import FormatError, read_npz, write_npz_atomic


def test_a_npy_file_and_a_truncated_file_are_clear_errors(tmp_path):
    np.save(tmp_path / "a.npy", np.arange(3))
    with pytest.raises(FormatError, match="single .npy array"):
        read_npz(tmp_path / "a.npy")
    write_npz_atomic(tmp_path / "t.npz", {"t": np.arange(1000.0)})
    data = (tmp_path / "t.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="cut.npz: not a readable .npz"):
        read_npz(tmp_path / "cut.npz")
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(FormatError, match="empty.npz"):
        read_npz(tmp_path / "empty.npz")


def test_written_to_exactly_the_path_asked(tmp_path):
    """np.savez would append '.npz' to a name without it; the atomic writer does not."""
    write_npz_atomic(tmp_path / "results", {"x": np.ones(2)})
    assert (tmp_path / "results").is_file() and not (tmp_path / "results.npz").exists()
    assert read_npz(tmp_path / "results")["x"].tolist() == [1.0, 1.0]


def test_a_failing_write_leaves_the_previous_file_and_no_partial_file(tmp_path):
    path = tmp_path / "r.npz"
    write_npz_atomic(path, {"x": np.arange(3)})
    before = path.read_bytes()

    class Boom:
        def __array__(self, *a, **k):
            raise RuntimeError("disk full (simulated)")

    with pytest.raises(RuntimeError, match="disk full"):
        write_npz_atomic(path, {"x": np.arange(5), "y": Boom()})
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["r.npz"]
    with pytest.raises(OSError, match="does not exist"):
        write_npz_atomic(tmp_path / "no" / "r.npz", {"x": np.arange(3)})


def test_large_float_members_are_stored_and_the_rest_deflated_and_numpy_reads_them_all(tmp_path):
    import zipfile

    from formats.npz import STORE_FLOATS_FROM_BYTES

    rng = np.random.default_rng(0)
    arrays = {"big": rng.normal(size=STORE_FLOATS_FROM_BYTES // 8 + 1), "small": rng.normal(size=10),
              "mask": rng.uniform(size=(500, 40)) < 0.5, "params_json": np.array('{"M": 3}'),
              "big_ints": np.arange(STORE_FLOATS_FROM_BYTES, dtype=np.int64)}
    path = write_npz_atomic(tmp_path / "r.npz", arrays)
    with zipfile.ZipFile(path) as zf:                       # the standard library's reading of the archive
        kinds = {i.filename: i.compress_type for i in zf.infolist()}
    assert kinds == {"big.npy": zipfile.ZIP_STORED, "small.npy": zipfile.ZIP_DEFLATED,
                     "mask.npy": zipfile.ZIP_DEFLATED, "params_json.npy": zipfile.ZIP_DEFLATED,
                     "big_ints.npy": zipfile.ZIP_DEFLATED}
    with np.load(path) as d:
        assert set(d.files) == set(arrays)
        for k, v in arrays.items():
            np.testing.assert_array_equal(d[k], v)
    path = write_npz_atomic(tmp_path / "u.npz", {"small": arrays["small"]}, compress=False)
    with zipfile.ZipFile(path) as zf:
        assert [i.compress_type for i in zf.infolist()] == [zipfile.ZIP_STORED]
    with pytest.raises(ValueError, match="allow_pickle"):    # no pickled objects in a data file
        write_npz_atomic(tmp_path / "o.npz", {"o": np.array([{}], dtype=object)})
    assert not (tmp_path / "o.npz").exists()
