"""Bad input: each raises an error naming the file and what was expected; nothing is skipped silently."""

import pickle
import shutil
import sqlite3

import numpy as np
import pytest

from resad_jax.data import toy, writer
from resad_jax.data.gpkg import DataFormatError, MapLayerError, NuPlanMap, resolve_map_path
from resad_jax.data.navsim import SceneFilter, SceneLoader, read_jpeg, read_log, read_pcd


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy_bad")
    toy.write_toy_dataset(root, logs=[("2021.06.03.14.10.45_veh-35_00001_00100", 15, {"seed": 0})],
                          full_size_log=None)
    return root


@pytest.fixture()
def copy_root(toy_root, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(toy_root, dst)
    return dst


def _log(root):
    return next((root / "navsim_logs" / "test").glob("*.pkl"))


def test_missing_log_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"navsim_logs/nope.*expected navsim_logs/nope/\*\.pkl"):
        SceneLoader(tmp_path, "nope")


def test_truncated_pickle(copy_root):
    p = _log(copy_root)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataFormatError, match=rf"{p.name}: truncated or unreadable log pickle.*list of frame dicts"):
        SceneLoader(copy_root, "test")
    with pytest.raises(DataFormatError, match=p.name):
        read_log(p)


def test_pickle_of_wrong_type(copy_root):
    p = _log(copy_root)
    p.write_bytes(pickle.dumps({"not": "a list"}))
    with pytest.raises(DataFormatError, match=rf"{p.name}: log pickle holds dict \(expected a list of frame dicts\)"):
        read_log(p)


def test_missing_frame_key(copy_root):
    p = _log(copy_root)
    frames = read_log(p)
    del frames[5]["ego_dynamic_state"]
    p.write_bytes(pickle.dumps(frames))
    loader = SceneLoader(copy_root, "test", SceneFilter(frame_interval=1))
    with pytest.raises(DataFormatError, match=rf"{p.name} frame 5: frame dict lacks keys \['ego_dynamic_state'\]"):
        loader.load(loader.tokens[1])  # window 1..14 contains frame 5


def test_missing_camera_and_lidar_files(copy_root):
    loader = SceneLoader(copy_root, "test")
    s = loader.load(loader.tokens[0])
    cam = s.current_frame.cameras["CAM_F0"].path
    cam.unlink()
    with pytest.raises(FileNotFoundError, match=rf"{cam.name}: camera image not found \(expected a JPEG file\)"):
        s.current_frame.load_camera("CAM_F0")
    s.current_frame.lidar_path.unlink()
    with pytest.raises(FileNotFoundError, match=r"\.pcd: LiDAR point cloud not found \(expected a binary \.pcd file\)"):
        s.current_frame.load_lidar()
    with pytest.raises(KeyError, match="no camera 'CAM_X'"):
        s.current_frame.load_camera("CAM_X")


@pytest.mark.parametrize("kind", ["garbage", "truncated", "png_named_jpg_ok"])
def test_undecodable_jpeg(copy_root, kind):
    loader = SceneLoader(copy_root, "test")
    f = loader.load(loader.tokens[0]).current_frame
    p = f.cameras["CAM_L0"].path
    if kind == "garbage":
        p.write_bytes(b"\x00\x01not a jpeg at all" * 10)
    elif kind == "truncated":
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 3])
    else:  # a decodable non-JPEG image still decodes (PIL sniffs the format)
        from PIL import Image

        Image.fromarray(np.zeros((4, 4, 3), dtype=np.uint8)).save(p, format="PNG")
        assert read_jpeg(p).shape == (4, 4, 3)
        return
    with pytest.raises(DataFormatError, match=rf"{p.name}: cannot decode the camera image \(expected a JPEG"):
        f.load_camera("CAM_L0")


HEADER = ("VERSION 0.7\nFIELDS x y z intensity ring lidar_info\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\n"
          "COUNT 1 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA binary\n")


@pytest.mark.parametrize(
    "header,extra,match",
    [
        (HEADER.replace(" lidar_info", " lidar_id"), b"", r"lack \['lidar_info'\] \(expected x y z intensity ring lidar_info\)"),
        (HEADER.replace("DATA binary", "DATA ascii"), b"", r"'DATA ascii' \(expected 'DATA binary'\)"),
        (HEADER.replace("COUNT 1 1 1 1 1 1", "COUNT 1 1 1 1 1 2"), b"", r"COUNT 1 1 1 1 1 2 \(expected all 1\)"),
        (HEADER.replace("VIEWPOINT", "VIEWPINT"), b"", r"unexpected PCD header key 'VIEWPINT'"),
        (HEADER.replace("POINTS 2\n", ""), b"", r"lacks \['points'\]"),
        (HEADER, b"\x00" * 30, r"PCD data truncated: 30 bytes after the header, expected 48"),
        ("VERSION 0.7\nFIELDS x y z\n", b"", r"header ended before a 'DATA' line"),
    ],
)
def test_pcd_with_wrong_header(tmp_path, header, extra, match):
    p = tmp_path / "bad.pcd"
    body = extra if extra else np.zeros((2, 6), dtype="<f4").tobytes()
    p.write_bytes(header.encode() + body)
    with pytest.raises(DataFormatError, match=rf"bad\.pcd: .*{match}"):
        read_pcd(p)


def test_map_without_needed_layer(tmp_path):
    layers = toy.toy_map_layers()
    del layers["lanes_polygons"]
    p = writer.write_map(tmp_path / "map.gpkg", layers)
    m = NuPlanMap(p)
    assert "lanes_polygons" in m.missing_layers()
    with pytest.raises(MapLayerError, match=r"map\.gpkg: map layer 'lanes_polygons' not found \(expected a GeoPackage table"):
        m.get_proximal_map_objects(toy.ORIGIN, 10.0, ["LANE"])
    # layers that do not need it still work
    assert m.get_proximal_map_ids(toy.ORIGIN, 5.0, ["INTERSECTION"]) == {"INTERSECTION": ["15000"]}
    # a column missing from a layer is named too
    layers = toy.toy_map_layers()
    p2 = tmp_path / "map2.gpkg"
    writer.write_map(p2, {"lanes_polygons": layers["lanes_polygons"], "lane_connectors": []})
    con = sqlite3.connect(p2)
    con.execute('ALTER TABLE "lanes_polygons" DROP COLUMN "lane_group_fid"')
    con.commit()
    con.close()
    with pytest.raises(MapLayerError, match=r"layer 'lanes_polygons' has no column 'lane_group_fid'"):
        NuPlanMap(p2).get_map_object("11000", "LANE")


def test_map_files_missing_or_corrupt(copy_root, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nuplan-maps-v1\.0\.json: map version file not found"):
        resolve_map_path(tmp_path, "us-nv-las-vegas-strip")
    loader = SceneLoader(copy_root, "test")
    gp = resolve_map_path(copy_root / "maps", "us-nv-las-vegas-strip")
    gp.unlink()
    with pytest.raises(FileNotFoundError, match=r"map\.gpkg: GeoPackage map of 'us-nv-las-vegas-strip' not found"):
        loader.load(loader.tokens[0])
    bad = tmp_path / "bad.gpkg"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(DataFormatError, match=r"bad\.gpkg: not a readable SQLite/GeoPackage file"):
        NuPlanMap(bad).tables
    with pytest.raises(KeyError, match=r"no object with id 99 in layer 'lanes_polygons'"):
        NuPlanMap(toy_map(tmp_path)).get_map_object("99", "LANE")


def toy_map(tmp_path):
    return writer.write_map(tmp_path / "ok.gpkg", toy.toy_map_layers())


def test_unknown_token_and_bad_filter(copy_root, tmp_path):
    loader = SceneLoader(copy_root, "test")
    with pytest.raises(KeyError, match=r"scene token 'ffff' is not in split 'test'"):
        loader.load("ffff")
    with pytest.raises(FileNotFoundError, match="scene-filter file not found"):
        SceneFilter.from_file(tmp_path / "missing.yaml")
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(DataFormatError, match=r"bad\.json: invalid JSON scene filter"):
        SceneFilter.from_file(p)
    with pytest.raises(ValueError, match="frame_interval=0"):
        SceneFilter(frame_interval=0)


def test_writer_rejects_bad_input(tmp_path):
    f = writer.make_frame(token="a" * 16, timestamp=1, log_name="log", ego_pose=(0, 0, 0))
    g = dict(f, timestamp=1)
    with pytest.raises(ValueError, match="timestamps are not strictly increasing"):
        writer.write_log(tmp_path, "test", "log", [f, g])
    with pytest.raises(ValueError, match=r"frame 0: missing keys \['cams'\]"):
        writer.write_log(tmp_path, "test", "log", [{k: v for k, v in f.items() if k != "cams"}])
    with pytest.raises(ValueError, match="unknown columns"):
        writer.write_map(tmp_path / "m.gpkg", {"walkways": [{"fid": 1, "geometry": np.zeros((3, 2)), "oops": 1}]})
    with pytest.raises(ValueError, match="expected \\[6, N\\]"):
        writer.write_pcd(tmp_path / "p.pcd", np.zeros((5, 5)))
    with pytest.raises(ValueError, match="unknown camera"):
        writer.make_frame(token="a", timestamp=1, log_name="l", ego_pose=(0, 0, 0), cams={"CAM_X": "x.jpg"})
