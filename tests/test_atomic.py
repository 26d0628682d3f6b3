"""relayjax.atomic: a file written whole under the exact name asked for."""

import numpy as np

from relayjax import atomic


def test_savez_keeps_the_name_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "pairs.cache"  # no .npz: np.savez would have appended one
    assert atomic.savez(path, {"a": np.arange(3)}) == path
    with np.load(path) as z:
        np.testing.assert_array_equal(z["a"], np.arange(3))
    assert [p.name for p in tmp_path.iterdir()] == ["pairs.cache"]


def test_savez_replaces_an_older_file(tmp_path):
    path = tmp_path / "s.npz"
    atomic.savez(path, {"a": np.zeros(2)})
    atomic.savez(path, {"b": np.ones(1)})
    with np.load(path) as z:
        assert z.files == ["b"]
