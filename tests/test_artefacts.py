"""Artefact I/O: atomic, reproducible, self-describing `.npz` files, checked on reading."""

from __future__ import annotations

import errno
import os
import zipfile

import numpy as np
import pytest

from worldmodels.core import artefacts
from worldmodels.core.artefacts import Field, atomic_write, load_npz, remove_temporaries, save_npz
from worldmodels.core.errors import UserError

SCHEMA = {"frames": Field(np.uint8, ("T+1", 4, 4, 3)), "actions": Field(np.float32, ("T", 2)),
          "seed": Field(np.int64, ())}


def arrays(T: int = 5) -> dict:
    rng = np.random.default_rng(0)
    return {"frames": rng.integers(0, 256, (T + 1, 4, 4, 3), dtype=np.uint8),
            "actions": rng.random((T, 2), dtype=np.float32), "seed": np.int64(42)}


def test_round_trip_with_settings(tmp_path):
    path = save_npz(tmp_path / "a.npz", arrays(), {"z_dim": 32, "game": "DoomTakeCover"})
    data = load_npz(path, SCHEMA)
    for key, value in arrays().items():
        assert data[key].dtype == value.dtype and (data[key] == value).all()
    assert data["settings"] == {"z_dim": 32, "game": "DoomTakeCover"}


def test_files_are_standard_npz(tmp_path):
    path = save_npz(tmp_path / "a.npz", arrays(), {})
    with zipfile.ZipFile(path) as archive:
        assert archive.testzip() is None  # every CRC checks
        assert sorted(archive.namelist()) == ["actions.npy", "frames.npy", "seed.npy", "settings.npy"]
        assert all(info.compress_type == zipfile.ZIP_DEFLATED for info in archive.infolist())
    with np.load(path, allow_pickle=False) as npz:
        assert (npz["frames"] == arrays()["frames"]).all()


def test_same_arrays_same_bytes(tmp_path):
    a = save_npz(tmp_path / "a.npz", arrays(), {"k": 1})
    b = save_npz(tmp_path / "b.npz", arrays(), {"k": 1})
    assert a.read_bytes() == b.read_bytes()


def test_frames_compress(tmp_path):
    frames = np.zeros((50, 64, 64, 3), np.uint8)
    frames[:, 20:40] = 200
    path = save_npz(tmp_path / "a.npz", {"frames": frames}, {})
    assert path.stat().st_size < frames.nbytes / 20


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("actions"), "missing key 'actions'"),
    (lambda d: d.update(actions=d["actions"].astype(np.float64)), "key 'actions' has dtype float64, expected float32"),
    (lambda d: d.update(actions=d["actions"][:-1]), r"key 'actions' has shape \(4, 2\), expected \(T, 2\) with T=5"),
    (lambda d: d.update(frames=d["frames"][:, :2]), r"key 'frames' has shape \(6, 2, 4, 3\)"),
    (lambda d: d.update(seed=np.array([1])), r"key 'seed' has shape \(1,\), expected \(\)"),
])
def test_schema_errors_name_the_file_and_key(tmp_path, change, message):
    data = arrays()
    change(data)
    path = save_npz(tmp_path / "bad.npz", data, {})
    with pytest.raises(UserError, match=message) as error:
        load_npz(path, SCHEMA)
    assert str(path) in str(error.value)


def test_corrupt_and_missing_files_are_named(tmp_path):
    path = save_npz(tmp_path / "a.npz", arrays(), {})
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(UserError, match=f"{path}: corrupt or unreadable"):
        load_npz(path)
    with pytest.raises(UserError, match="missing.npz: file not found"):
        load_npz(tmp_path / "missing.npz")


def test_a_flipped_byte_fails_the_crc(tmp_path):
    frames = np.random.default_rng(1).integers(0, 256, (20, 16, 16, 3), dtype=np.uint8)
    path = save_npz(tmp_path / "a.npz", {"frames": frames}, {})
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(UserError, match="corrupt or unreadable"):
        load_npz(path)


def test_pickled_arrays_are_never_loaded(tmp_path):
    path = tmp_path / "pickled.npz"
    np.savez(path, objects=np.array([{"a": 1}], dtype=object))
    with pytest.raises(UserError, match="corrupt or unreadable"):
        load_npz(path)
    with pytest.raises(ValueError, match="dtype object"):
        save_npz(tmp_path / "x.npz", {"objects": np.array([{"a": 1}], dtype=object)}, {})


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = save_npz(tmp_path / "a.npz", arrays(), {"version": 1})
    with pytest.raises(RuntimeError):
        with atomic_write(path) as temporary:
            temporary.write_bytes(b"half")
            raise RuntimeError("crash")
    assert load_npz(path)["settings"] == {"version": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


def test_a_full_disk_is_one_clear_error_and_loses_nothing(tmp_path, monkeypatch):
    path = save_npz(tmp_path / "a.npz", arrays(), {"version": 1})

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(artefacts, "_write_npz", full)
    with pytest.raises(UserError, match=f"{path}: disk full while writing"):
        save_npz(path, arrays(), {"version": 2})
    monkeypatch.undo()
    assert load_npz(path)["settings"] == {"version": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


def test_temporaries_of_an_interrupted_writer_are_removed(tmp_path):
    (tmp_path / ".rollout_000001.npz.123.tmp").write_bytes(b"x")
    (tmp_path / "rollout_000002.npz").write_bytes(b"y")
    assert remove_temporaries(tmp_path) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["rollout_000002.npz"]


def test_a_snapshot_of_another_devices_generator_is_refused_in_one_line(tmp_path):
    import torch

    from worldmodels.core.checkpoints import load_snapshot, save_snapshot

    model = torch.nn.Linear(2, 2)
    optimizer = torch.optim.Adam(model.parameters())
    path = tmp_path / "snapshot.npz"
    save_snapshot(path, model, optimizer, torch.Generator().manual_seed(1), {"epoch": 1}, {})
    data = dict(load_npz(path))
    data["rng"] = data["rng"][:16]  # a CUDA generator's state (a seed and an offset), not the CPU's 5,056 bytes
    save_npz(path, {k: v for k, v in data.items() if k != "settings"}, {})
    with pytest.raises(UserError, match=r"snapshot.npz: its random generator is not a cpu generator"):
        load_snapshot(path, model, optimizer, torch.Generator())
