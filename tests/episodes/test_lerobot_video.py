"""LeRobot camera videos: the v3.0 writer, frame-exact decoding (v3.0 packed files and v2.x per-episode files),
image features, and the errors for bad input."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as papq
import pytest

from omnisat_train.data.embodiment import EmbodimentSpec
from omnisat_train.data.spec_episodes import read_spec_episodes
from omnisat_train.episodes.lerobot import iter_lerobot, read_lerobot
from omnisat_train.episodes.lerobot_write import DEFAULT_FEATURES, LeRobotWriter
from omnisat_train.episodes.video import decode_frames, encode_video
from omnisat_train.tokenizer.layout import ActionLayout

pytest.importorskip("av")

FPS = 80
CAM = "observation.images.corner"
LAYOUT = ActionLayout(dim=4, position=(0, 1, 2), gripper=(3,))
LENGTHS = (20, 23, 17)
#: Max abs pixel error of the h264 round trip on these solid-color frames (measured: 1 in yuv444p, 3 in yuv420p).
CODEC_TOL = 4
#: Neighbouring source frames differ by at least this much (max abs), so a frame off by one cannot pass.
NEIGHBOUR_GAP = 60
FEATURES = {
    CAM: {"dtype": "video", "shape": [64, 64, 3]},
    "observation.state": {"dtype": "float32", "shape": [39]},
    "action": {"dtype": "float32", "shape": [4]},
}


def solid_frames(start: int, n: int, size: tuple[int, int] = (64, 64)) -> np.ndarray:
    """Frame ``g`` (global index) is one solid color; consecutive colors differ by >= 67 in red."""
    g = np.arange(start, start + n)
    colors = np.stack([(g * 67) % 256, (g * 131 + 40) % 256, (g * 29 + 90) % 256], axis=1).astype(np.uint8)
    return np.broadcast_to(colors[:, None, None, :], (n, *size, 3)).copy()


def episodes_data(seed: int = 0) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out, start = [], 0
    for n in LENGTHS:
        out.append({
            CAM: solid_frames(start, n),
            "observation.state": rng.normal(size=(n, 39)).astype(np.float32),
            "action": rng.uniform(-1, 1, size=(n, 4)).astype(np.float32),
        })  # fmt: skip
        start += n
    return out


def write_dataset(root: Path, features: dict = FEATURES, **kwargs: object) -> list[dict[str, np.ndarray]]:
    data = episodes_data()
    if CAM not in features:
        data = [{k: v for k, v in d.items() if k in features} for d in data]
    with LeRobotWriter(root, fps=FPS, robot_type="sawyer", features=features, **kwargs) as w:
        for i, d in enumerate(data):
            w.add_episode(d, task=f"reach goal {i % 2}")
    return data


def assert_frames_exact(decoded: np.ndarray, source: np.ndarray) -> None:
    """Each decoded frame matches its source within the codec tolerance and is far from the source's neighbours."""
    d = decoded.astype(int)
    s = source.astype(int)
    assert np.abs(d - s).max() <= CODEC_TOL
    for t in range(len(s)):
        for n in (t - 1, t + 1):
            if 0 <= n < len(s):
                assert np.abs(d[t] - s[n]).max() >= NEIGHBOUR_GAP - CODEC_TOL


@pytest.fixture(scope="module")
def v3(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, np.ndarray]]]:
    root = tmp_path_factory.mktemp("lerobot") / "metaworld_v3"
    return root, write_dataset(root)


# --- v3.0 written by LeRobotWriter ---------------------------------------------------------------------------------


def test_v3_roundtrip_is_frame_exact_across_packed_episodes(v3):
    root, data = v3
    videos = list((root / "videos").rglob("*.mp4"))
    assert [p.relative_to(root).as_posix() for p in videos] == [f"videos/{CAM}/chunk-000/file-000.mp4"]
    eps = read_lerobot(
        root, embodiment="sawyer", layout=LAYOUT, image_keys=[CAM], state_keys=["observation.state"]
    )
    assert [len(e) for e in eps] == list(LENGTHS)
    for ep, d in zip(eps, data):
        assert ep.frames.shape == (len(ep), 1, 64, 64, 3) and ep.fps == FPS
        assert_frames_exact(ep.frames[:, 0], d[CAM])
        np.testing.assert_array_equal(ep.actions, d["action"])
        np.testing.assert_array_equal(ep.state, d["observation.state"])
        assert ep.meta["state_keys"] == ["observation.state"]
    assert [e.instruction for e in eps] == ["reach goal 0", "reach goal 1", "reach goal 0"]
    # Episode boundaries in the one packed file: episode i's first frame is not episode i-1's last.
    for prev, nxt in itertools.pairwise(eps):
        assert (
            np.abs(nxt.frames[0, 0].astype(int) - prev.frames[-1, 0].astype(int)).max()
            >= NEIGHBOUR_GAP - CODEC_TOL
        )
    meta = papq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    starts = np.r_[0, np.cumsum(LENGTHS)[:-1]] / FPS
    np.testing.assert_allclose(meta[f"videos/{CAM}/from_timestamp"], starts)
    np.testing.assert_allclose(meta[f"videos/{CAM}/to_timestamp"], np.cumsum(LENGTHS) / FPS)
    assert meta["dataset_from_index"] == [0, 20, 43] and meta["dataset_to_index"] == [20, 43, 60]


def test_nearest_frame_and_tolerance(v3):
    root, data = v3
    path = root / f"videos/{CAM}/chunk-000/file-000.mp4"
    src = np.concatenate([d[CAM] for d in data])
    period = 1 / FPS
    idx = np.array([0, 5, 19, 20, 42, 43, 59])
    # Off by 0.4 of a period still lands on the nearest frame.
    got = decode_frames(path, idx * period + 0.4 * period, tolerance_s=0.5 * period)
    assert np.abs(got.astype(int) - src[idx].astype(int)).max() <= CODEC_TOL
    got = decode_frames(path, idx * period - 0.4 * period + 1e-9, tolerance_s=0.5 * period)
    assert np.abs(got.astype(int) - src[idx].astype(int)).max() <= CODEC_TOL
    # Past the end of the video: the nearest frame (the last) is too far.
    with pytest.raises(
        ValueError, match=r"file-000\.mp4: no frame at 0\.8000 s.*nearest decoded frame is at 0\.7375"
    ):
        decode_frames(path, [59 * period, 64 * period], tolerance_s=0.5 * period)
    with pytest.raises(
        ValueError, match=r"file-000\.mp4: no frame at 2\.0000 s: the nearest decoded frame is at 0\.7375"
    ):
        decode_frames(path, [2.0, 2.1], tolerance_s=0.5 * period)
    # A tighter tolerance than the offset is an error, not a silent pick.
    with pytest.raises(ValueError, match="no frame at"):
        decode_frames(path, [10 * period + 0.3 * period], tolerance_s=0.2 * period)


def test_resize_to_the_vq_input_size(v3):
    root, data = v3
    eps = read_lerobot(root, embodiment="sawyer", layout=LAYOUT, image_keys=[CAM], image_size=(32, 48))
    assert eps[0].frames.shape == (20, 1, 32, 48, 3)
    assert np.abs(eps[1].frames[:, 0].astype(int) - data[1][CAM][:, :32, :48].astype(int)).max() <= CODEC_TOL


def test_written_dataset_has_the_fields_lerobot_expects(v3):
    root, _ = v3
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS and info["robot_type"] == "sawyer"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 60, 2)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert info["chunks_size"] == 1000 and info["splits"] == {"train": "0:3"}
    for key in [*FEATURES, *DEFAULT_FEATURES]:
        assert {"dtype", "shape", "names"} <= set(info["features"][key]), key
    assert info["features"][CAM]["names"] == ["height", "width", "channels"]
    assert info["features"][CAM]["info"]["video.codec"] == "h264"
    assert info["features"]["observation.state"]["shape"] == [39]

    data = papq.read_table(root / "data/chunk-000/file-000.parquet")
    assert set(data.column_names) == {"observation.state", "action", *DEFAULT_FEATURES}
    np.testing.assert_array_equal(data["index"].to_numpy(), np.arange(60))
    np.testing.assert_array_equal(data["episode_index"].to_numpy(), np.repeat([0, 1, 2], LENGTHS))
    np.testing.assert_array_equal(
        data["frame_index"].to_numpy(), np.concatenate([np.arange(n) for n in LENGTHS])
    )
    np.testing.assert_allclose(
        data["timestamp"].to_numpy(), np.concatenate([np.arange(n) for n in LENGTHS]) / FPS
    )
    np.testing.assert_array_equal(data["task_index"].to_numpy(), np.repeat([0, 1, 0], LENGTHS))

    episodes = papq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    need = {"episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
            "dataset_to_index", f"videos/{CAM}/chunk_index", f"videos/{CAM}/file_index",
            f"videos/{CAM}/from_timestamp", f"videos/{CAM}/to_timestamp", "meta/episodes/chunk_index",
            "meta/episodes/file_index", "stats/action/mean", f"stats/{CAM}/std"}  # fmt: skip
    assert need <= set(episodes.column_names)
    assert episodes["tasks"].to_pylist() == [["reach goal 0"], ["reach goal 1"], ["reach goal 0"]]

    stats = json.loads((root / "meta/stats.json").read_text())
    assert {"min", "max", "mean", "std", "count", "q01", "q99"} <= set(stats["action"])
    assert np.asarray(stats[CAM]["mean"]).shape == (3, 1, 1) and stats["action"]["count"] == [60]
    all_actions = np.concatenate([d["action"] for d in episodes_data()])
    np.testing.assert_allclose(stats["action"]["mean"], all_actions.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], all_actions.std(0), rtol=1e-5, atol=1e-6)

    # LeRobot reads meta/tasks.parquet with pandas and looks tasks up by the index.
    pd = pytest.importorskip("pandas")
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert list(tasks.index) == ["reach goal 0", "reach goal 1"] and list(tasks["task_index"]) == [0, 1]
    # ...and casts the data files to the HF features built from info.json (get_hf_features_from_features).
    datasets = pytest.importorskip("datasets")
    hf = {}
    for key, ft in info["features"].items():
        if ft["dtype"] == "video":
            continue
        value = datasets.Value(ft["dtype"])
        hf[key] = value if ft["shape"] == [1] else datasets.Sequence(length=ft["shape"][0], feature=value)
    schema = datasets.Features(hf).arrow_schema
    assert data.cast(schema).schema.equals(data.schema)


def test_image_features_stored_as_png(tmp_path):
    feats = {CAM: {"dtype": "image", "shape": [64, 64, 3]}, "action": {"dtype": "float32", "shape": [4]}}
    root = tmp_path / "img"
    data = episodes_data()
    with LeRobotWriter(root, fps=FPS, features=feats) as w:
        for d in data:
            w.add_episode({CAM: d[CAM], "action": d["action"]}, task="t")
    assert not (root / "videos").exists()
    assert json.loads((root / "meta/info.json").read_text())["video_path"] is None
    eps = iter_lerobot(root, embodiment="s", layout=LAYOUT, image_keys=[CAM])
    for ep, d in zip(eps, data, strict=True):
        np.testing.assert_array_equal(ep.frames[:, 0], d[CAM])  # PNG is lossless
    # The image column is what HF datasets' Image() feature reads (struct<bytes, path>), as LeRobot loads it.
    datasets = pytest.importorskip("datasets")
    table = papq.read_table(root / "data/chunk-000/file-000.parquet", columns=[CAM])
    assert (
        table.schema.field(CAM).type
        == datasets.Features({CAM: datasets.Image()}).arrow_schema.field(CAM).type
    )


# --- v2.x: one mp4 per episode and camera -------------------------------------------------------------------------


def test_v2_one_video_per_episode(tmp_path):
    root = tmp_path / "v21"
    data = episodes_data()
    info = {
        "codebase_version": "v2.1", "fps": FPS, "chunks_size": 1000,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {CAM: {"dtype": "video", "shape": [64, 64, 3], "names": ["height", "width", "channels"]},
                     "action": {"dtype": "float32", "shape": [4], "names": None}},
    }  # fmt: skip
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "reach"}) + "\n")
    (root / "data/chunk-000").mkdir(parents=True)
    for e, d in enumerate(data):
        n = len(d["action"])
        # LeRobot's encodings: h264 yuv420p, and for episode 1 AV1 (libsvtav1 yuv420p, encode_video_frames' default).
        codec, crf = ("libsvtav1", 20) if e == 1 else ("libx264", 10)
        encode_video(root / info["video_path"].format(episode_chunk=0, video_key=CAM, episode_index=e),
                     d[CAM], fps=FPS, codec=codec, pix_fmt="yuv420p", crf=crf)  # fmt: skip
        papq.write_table(pa.table({
            "action": pa.FixedSizeListArray.from_arrays(pa.array(d["action"].reshape(-1)), 4),
            "timestamp": pa.array(np.arange(n, dtype=np.float32) / FPS),
            "frame_index": pa.array(np.arange(n)), "episode_index": pa.array(np.full(n, e)),
            "task_index": pa.array(np.zeros(n, dtype=np.int64)),
        }), root / f"data/chunk-000/episode_{e:06d}.parquet")  # fmt: skip
    eps = read_lerobot(root, embodiment="s", layout=LAYOUT, image_keys=[CAM])
    for ep, d in zip(eps, data):
        assert_frames_exact(ep.frames[:, 0], d[CAM])
        assert ep.instruction == "reach"
    (root / info["video_path"].format(episode_chunk=0, video_key=CAM, episode_index=1)).unlink()
    with pytest.raises(ValueError, match=rf"{CAM}/episode_000001\.mp4: video file not found"):
        read_lerobot(root, embodiment="s", layout=LAYOUT, image_keys=[CAM])


# --- bad input ----------------------------------------------------------------------------------------------------


def test_bad_camera_keys_and_videos(v3, tmp_path):
    root, _ = v3
    with pytest.raises(
        ValueError, match=r"camera key 'observation.images.top' is not a feature \(cameras: \['observation"
    ):
        read_lerobot(root, embodiment="s", layout=LAYOUT, image_keys=["observation.images.top"])
    with pytest.raises(ValueError, match=r"feature 'action' has dtype 'float32', not video/image"):
        read_lerobot(root, embodiment="s", layout=LAYOUT, image_keys=["action"])
    with pytest.raises(ValueError, match=r"state key 'observation\.images\.corner' is not a numeric feature"):
        read_lerobot(root, embodiment="s", layout=LAYOUT, state_keys=[CAM])

    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    (broken / f"videos/{CAM}/chunk-000/file-000.mp4").unlink()
    with pytest.raises(ValueError, match=rf"videos/{CAM}/chunk-000/file-000\.mp4: video file not found"):
        read_lerobot(broken, embodiment="s", layout=LAYOUT, image_keys=[CAM])
    (broken / f"videos/{CAM}/chunk-000/file-000.mp4").write_bytes(b"not a video")
    with pytest.raises(ValueError, match=r"file-000\.mp4: not a readable video"):
        read_lerobot(broken, embodiment="s", layout=LAYOUT, image_keys=[CAM])

    # An episode whose from_timestamp points past the end of the packed file.
    shifted = tmp_path / "shifted"
    shutil.copytree(root, shifted)
    ep_file = shifted / "meta/episodes/chunk-000/file-000.parquet"
    t = papq.read_table(ep_file)
    col = f"videos/{CAM}/from_timestamp"
    t = t.set_column(t.column_names.index(col), col, pa.array([0.0, 20 / FPS, 50 / FPS]))
    papq.write_table(t, ep_file)
    with pytest.raises(ValueError, match=r"file-000\.mp4: no frame at 0\.7500 s"):
        read_lerobot(shifted, embodiment="s", layout=LAYOUT, image_keys=[CAM])
    # v3.0 videos without meta/episodes cannot be located.
    shutil.rmtree(shifted / "meta/episodes")
    with pytest.raises(ValueError, match=r"v3\.0 videos need meta/episodes"):
        read_lerobot(shifted, embodiment="s", layout=LAYOUT, image_keys=[CAM])


def test_writer_refuses_bad_input_and_is_atomic(tmp_path):
    root = tmp_path / "ds"
    d = episodes_data()[0]
    with (
        pytest.raises(ValueError, match="must be uint8"),
        LeRobotWriter(root, fps=FPS, features=FEATURES) as w,
    ):
        w.add_episode({**d, CAM: d[CAM].astype(np.float32)}, task="t")
    assert not root.exists() and not list(tmp_path.iterdir())  # nothing half-written, no temp folder left
    with (
        pytest.raises(ValueError, match=r"missing features \['action'\]"),
        LeRobotWriter(root, fps=FPS, features=FEATURES) as w,
    ):
        w.add_episode({k: v for k, v in episodes_data()[0].items() if k != "action"}, task="t")
    with pytest.raises(ValueError, match="no episodes added"):
        LeRobotWriter(root, fps=FPS, features=FEATURES).finalize()
    with pytest.raises(ValueError, match="written by the writer itself"):
        LeRobotWriter(root, fps=FPS, features={"index": {"dtype": "int64", "shape": [1]}})
    with pytest.raises(ValueError, match=r"shape must be \[H, W, 3\]"):
        LeRobotWriter(root, fps=FPS, features={CAM: {"dtype": "video", "shape": [3, 64, 64]}})
    assert not root.exists()
    write_dataset(root, features={"action": FEATURES["action"]})
    with pytest.raises(ValueError, match="already exists"):
        LeRobotWriter(root, fps=FPS, features=FEATURES)


def test_pretokenize_spec_reads_lerobot_camera_views(v3):
    root, data = v3
    spec = EmbodimentSpec.from_dict({
        "name": "sawyer", "source": {"format": "lerobot", "path": str(root), "image_size": [32, 32]},
        "layout": LAYOUT.to_dict(), "fps": FPS, "chunk_s": 0.1, "keyframe_stride_s": 0.1, "camera_views": [CAM],
    })  # fmt: skip
    eps = read_spec_episodes(spec)
    assert [e.frames.shape for e in eps] == [(n, 1, 32, 32, 3) for n in LENGTHS]
    assert np.abs(eps[2].frames[:, 0].astype(int) - data[2][CAM][:, :32, :32].astype(int)).max() <= CODEC_TOL


def test_files_roll_over_to_new_files_and_chunks(tmp_path):
    """Tiny size limits put each episode in its own data and video file, 2 files per chunk; reading is still exact."""
    root = tmp_path / "rolled"
    data = write_dataset(root, chunks_size=2, data_files_size_in_mb=1e-4, video_files_size_in_mb=1e-4)
    files = sorted(
        p.relative_to(root).as_posix() for p in root.rglob("*") if p.suffix in (".mp4", ".parquet")
    )
    assert [f for f in files if f.startswith(("data/", "videos/"))] == [
        "data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet", "data/chunk-001/file-000.parquet",
        f"videos/{CAM}/chunk-000/file-000.mp4", f"videos/{CAM}/chunk-000/file-001.mp4",
        f"videos/{CAM}/chunk-001/file-000.mp4",
    ]  # fmt: skip
    meta = papq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert meta[f"videos/{CAM}/from_timestamp"] == [0.0, 0.0, 0.0]
    assert list(zip(meta["data/chunk_index"], meta["data/file_index"])) == [(0, 0), (0, 1), (1, 0)]
    eps = read_lerobot(root, embodiment="s", layout=LAYOUT, image_keys=[CAM])
    for ep, d in zip(eps, data, strict=True):
        assert_frames_exact(ep.frames[:, 0], d[CAM])
        np.testing.assert_array_equal(ep.actions, d["action"])


def test_image_stats_from_histograms_match_numpy():
    from omnisat_train.episodes.lerobot_write import QUANTILES, _episode_stats

    rng = np.random.default_rng(0)
    for x in (
        rng.integers(0, 256, (7, 5, 6, 3), dtype=np.uint8),
        solid_frames(0, 9),
        np.full((2, 3, 3, 3), 7, np.uint8),
    ):
        got = _episode_stats(x, "video")
        v = x.reshape(-1, 3).astype(np.float64) / 255
        ref = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0)}
        ref.update({f"q{round(q * 100):02d}": np.quantile(v, q, axis=0) for q in QUANTILES})
        for k, r in ref.items():
            assert got[k].shape == (3, 1, 1)
            np.testing.assert_allclose(got[k].ravel(), r, atol=1e-12, err_msg=k)
        assert got["count"].tolist() == [len(x)]
