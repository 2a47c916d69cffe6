"""`python -m resad_jax.data verify`: complete splits pass, each kind of missing / broken input fails."""

import pickle
import shutil
import subprocess
import sys

import pytest

from resad_jax.data import toy, writer
from resad_jax.data.navsim import read_log
from resad_jax.data.verify import main, verify_split

REPO = __import__("pathlib").Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy_verify")
    toy.write_toy_dataset(root, logs=[("2021.06.03.14.10.45_veh-35_00001_00100", 16, {"seed": 0}),
                                      ("2021.06.04.10.00.00_veh-36_00200_00300", 14, {"seed": 1})],
                          full_size_log=None)
    return root


@pytest.fixture()
def ds(toy_root, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(toy_root, dst)
    return dst


def test_complete_split_passes(ds, capsys):
    rep = verify_split(ds, "test")
    assert rep.ok, rep.problems()
    assert rep.num_logs == 2 and rep.num_frames == 30 and rep.num_scenes == 4
    assert sorted(rep.scenes_per_log.values()) == [1, 3]
    assert rep.sensor_files_checked == 4 * 9  # current frame of 4 scenes x (8 cameras + lidar)
    assert rep.sensor_files_decoded > 0
    assert main(["verify", "--data-root", str(ds), "--split", "test"]) == 0
    out = capsys.readouterr().out
    assert "scenes: 4" in out and "OK" in out
    rep = verify_split(ds, "test", sensor_frames="all")
    assert rep.ok and rep.sensor_files_checked == 30 * 9


def test_fixture_split_passes(fixtures_dir):
    ds = fixtures_dir / "navsim_mini" / "dataset"
    if not ds.is_dir():
        pytest.skip("navsim_mini fixture not found")
    rep = verify_split(ds, "test", sensor_frames="history")
    assert rep.ok, rep.problems()
    assert rep.num_logs == 2 and rep.num_scenes == 14 and rep.num_frames == 40


def test_missing_sensor_file_fails(ds, tmp_path):
    frames = read_log(next((ds / "navsim_logs" / "test").glob("*veh-35*.pkl")))
    cam = ds / "sensor_blobs" / "test" / frames[3]["cams"]["CAM_B0"]["data_path"]
    pcd = ds / "sensor_blobs" / "test" / frames[4]["lidar_path"]
    cam.unlink()
    pcd.unlink()
    rep = verify_split(ds, "test")
    assert not rep.ok
    assert any(str(cam) in p and "expected a JPEG" in p for p in rep.missing_files)
    assert any(str(pcd) in p and "binary PCD" in p for p in rep.missing_files)
    js = tmp_path / "r.json"
    assert main(["verify", "--data-root", str(ds), "--split", "test", "--json", str(js)]) == 1
    assert '"ok": false' in js.read_text()


def test_unreadable_sensor_file_fails(ds):
    frames = read_log(next((ds / "navsim_logs" / "test").glob("*veh-35*.pkl")))
    cam = ds / "sensor_blobs" / "test" / frames[3]["cams"]["CAM_F0"]["data_path"]
    cam.write_bytes(b"broken")
    rep = verify_split(ds, "test", decode_frames=100)
    assert not rep.ok and any(cam.name in p and "cannot decode" in p for p in rep.unreadable_files)


def test_truncated_pickle_and_missing_keys_fail(ds):
    logs = sorted((ds / "navsim_logs" / "test").glob("*.pkl"))
    data = logs[0].read_bytes()
    logs[0].write_bytes(data[:100])
    frames = read_log(logs[1])
    del frames[0]["anns"]["track_tokens"]
    del frames[13]["cams"]
    logs[1].write_bytes(pickle.dumps(frames))
    rep = verify_split(ds, "test", sample_frames=100)
    assert not rep.ok
    assert any(logs[0].name in p and "truncated" in p for p in rep.unreadable_files)
    assert any(f"{logs[1].name} frame 0: anns lacks ['track_tokens']" in p for p in rep.missing_keys)
    assert any(f"{logs[1].name} frame 13: ['cams']" in p for p in rep.missing_keys)


def test_missing_map_layer_and_map_fail(ds):
    layers = toy.toy_map_layers()
    del layers["walkways"], layers["baseline_paths"]
    writer.write_maps(ds / "maps", {"us-nv-las-vegas-strip": layers}, overwrite=True)
    rep = verify_split(ds, "test")
    assert not rep.ok
    assert any("'walkways'" in p for p in rep.missing_map_layers)
    assert any("'baseline_paths'" in p for p in rep.missing_map_layers)
    shutil.rmtree(ds / "maps" / "us-nv-las-vegas-strip")
    rep = verify_split(ds, "test")
    assert any("GeoPackage map of 'us-nv-las-vegas-strip' not found" in p for p in rep.missing_files)


def test_empty_or_absent_split_fails(tmp_path):
    assert main(["verify", "--data-root", str(tmp_path), "--split", "test"]) == 1
    (tmp_path / "navsim_logs" / "test").mkdir(parents=True)
    rep = verify_split(tmp_path, "test")
    assert not rep.ok and any("no log pickles" in p for p in rep.problems())


def test_cli_entry_point(ds):
    r = subprocess.run([sys.executable, "-m", "resad_jax.data", "verify", "--data-root", str(ds), "--split", "test"],
                       capture_output=True, text=True, cwd=REPO, env={"PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu",
                                                                       "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stdout + r.stderr
    assert "scenes: 4" in r.stdout
