"""`densetact prepare` on a small recorded dataset: features, flow, metadata, split, train-only stats, errors."""

import json

import numpy as np
import pytest
from fixtures.recorded import IMAGE_KEYS, make_recorded_dataset, sensor_frames

from lerobot_densetact.cli.options import DatasetRef
from lerobot_densetact.cli.prepare import PrepareConfig, PreparedDatasetRef, prepare
from lerobot_densetact.constants import (
    FLOW_FEATURES,
    FLOW_SHAPE,
    FRAME_INTERVAL_FEATURES,
    RECORDED_STATE_FEATURES,
    STATE_FEATURES,
)
from lerobot_densetact.data.labels import format_task, parse_task
from lerobot_densetact.data.prepare import load_flow_metadata
from lerobot_densetact.data.split import load_split
from lerobot_densetact.errors import DenseTactError
from lerobot_densetact.tactile.flow import flow_sequence

FRAMES = 10
METHOD = "farneback_quarter"  # fast; the faithful method is exercised in test_flow.py
LABELS = [("cloth", k) for _ in range(3) for k in range(4)]  # 3 episodes per class


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    base = tmp_path_factory.mktemp("prepare")
    recorded = make_recorded_dataset(base / "rec", labels=LABELS, frames=FRAMES)
    result = prepare(
        PrepareConfig(DatasetRef("local/rec", recorded), flow_method=METHOD, num_workers=2, progress=False)
    )
    return recorded, result


def _read(root, repo_id="local/rec_flow", **kwargs):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset(repo_id, root=root, **kwargs)


def test_default_output_and_features(prepared):
    recorded, result = prepared
    assert result.root == recorded.parent / "rec_flow" and result.repo_id == "local/rec_flow"
    ds = _read(result.root)
    assert ds.fps == 10 and ds.num_episodes == len(LABELS) and ds.num_frames == len(LABELS) * FRAMES
    assert not ds.meta.video_keys and not (result.root / "videos").exists()
    for key in FLOW_FEATURES.values():
        assert ds.features[key]["dtype"] == "float32" and tuple(ds.features[key]["shape"]) == FLOW_SHAPE
    assert ds.features["observation.state"]["names"] == list(STATE_FEATURES)
    assert not any(k.startswith("observation.images") for k in ds.features)


def test_flow_values_state_and_tasks(prepared):
    recorded, result = prepared
    src, ds = _read(recorded, "local/rec"), _read(result.root)
    for ep in (0, 5):
        start = ds.meta.episodes[ep]["dataset_from_index"]
        first, later = ds[start], ds[start + 1]
        for key in FLOW_FEATURES.values():
            assert first[key].shape == FLOW_SHAPE and not first[key].any()  # frame 0: zero flow
            assert later[key][0].mean() > 0.5  # the texture moves
        assert first["task"] == src.meta.episodes[ep]["tasks"][0]
        assert parse_task(first["task"]).layers == LABELS[ep][1]
        src_start = src.meta.episodes[ep]["dataset_from_index"]
        assert np.array_equal(
            later["observation.state"].numpy(), src.hf_dataset[src_start + 1]["observation.state"].numpy()
        )
        assert np.array_equal(later["action"].numpy(), src.hf_dataset[src_start + 1]["action"].numpy())


def test_flow_from_the_video_matches_flow_from_the_raw_frames(prepared):
    _, result = prepared
    ds = _read(result.root)
    ep = 2  # left sensor: amplitude 1 + 0.5 * layers
    raw, _ = sensor_frames(FRAMES, amplitude_px=1.0 + 0.5 * LABELS[ep][1], seed=2 * ep)
    from_raw = flow_sequence(raw, METHOD)[:, 0]
    start = ds.meta.episodes[ep]["dataset_from_index"]
    from_video = np.stack([ds[start + t][FLOW_FEATURES["tactile_left"]][0].numpy() for t in range(FRAMES)])
    assert np.abs(from_video - from_raw).mean() < 0.25 * from_raw.mean()


def test_metadata_records_the_method(prepared):
    _, result = prepared
    meta = load_flow_metadata(result.root)
    assert meta["method"] == METHOD and meta["algorithm"] == "farneback"
    assert meta["compute_size"] == [256, 192] and meta["pool_factor"] == 2
    assert meta["params"]["winsize"] == 8 and meta["reference_size"] == [1024, 768]
    assert "1024x768" in meta["units"] and meta["source"]["frame_size"]["tactile_left"] == [[128, 96]]


def test_flow_without_frame_intervals_is_not_rescaled(prepared):
    _, result = prepared
    meta = load_flow_metadata(result.root)
    assert meta["rescaled_to_interval_s"] is None and meta["frame_interval_features"] is None


@pytest.mark.slow
def test_flow_is_rescaled_to_the_nominal_interval_with_the_recorded_frame_intervals(tmp_path):
    """The same frames recorded with the gripper's frame intervals and without: a pair stamped twice the
    nominal 0.1 s apart has half the flow, one stamped 1 ms apart (a glitch) four times (the clip)."""
    intervals = [0.1] * FRAMES
    intervals[2], intervals[6] = 0.2, 0.001  # frames 2 and 6 move (the fixture's sine stands still at 3, 8)
    labels = [("cloth", 1)] * 4
    common = {"labels": labels, "frames": FRAMES, "width": 64, "height": 48, "video": False}
    plain = make_recorded_dataset(tmp_path / "plain", repo_id="local/plain", **common)
    stamped = make_recorded_dataset(
        tmp_path / "stamped", repo_id="local/stamped", frame_intervals_s=intervals, **common
    )
    results = {
        name: prepare(
            PrepareConfig(
                DatasetRef(f"local/{name}", root), flow_method=METHOD, num_workers=1, progress=False
            )
        )
        for name, root in (("plain", plain), ("stamped", stamped))
    }
    meta = load_flow_metadata(results["stamped"].root)
    assert meta["rescaled_to_interval_s"] == pytest.approx(0.1)
    assert meta["frame_interval_features"] == FRAME_INTERVAL_FEATURES
    assert load_flow_metadata(results["plain"].root)["rescaled_to_interval_s"] is None
    ds = {name: _read(r.root, r.repo_id).hf_dataset.with_format("numpy") for name, r in results.items()}
    assert ds["stamped"].features["observation.state"].length == len(RECORDED_STATE_FEATURES)
    expected = np.ones(FRAMES)
    expected[2], expected[6] = 0.5, 4.0
    for key in FLOW_FEATURES.values():
        plain_flow, stamped_flow = (np.stack(d[key][:FRAMES]) for d in (ds["plain"], ds["stamped"]))
        moved = plain_flow[:, 0].sum(axis=(1, 2))
        assert (moved[[2, 6]] > 0.1 * moved.max()).all()  # the rescaled pairs move: no 0 / 0 below
        ratio = stamped_flow[:, 0].sum(axis=(1, 2)) / np.maximum(moved, 1e-12)
        np.testing.assert_allclose(ratio[moved > 0], expected[moved > 0], rtol=1e-5)
        np.testing.assert_array_equal(stamped_flow[:, 1], plain_flow[:, 1])


def test_split_is_written_and_stratified(prepared):
    _, result = prepared
    split = load_split(result.root)
    assert split == result.split
    for cls in range(4):
        parts = split["by_class"][str(cls)]
        assert [len(parts[k]) for k in ("train", "val", "test")] == [1, 1, 1]
        assert all(LABELS[ep][1] == cls for k in ("train", "val", "test") for ep in parts[k])


def test_stats_come_from_train_episodes_only(prepared):
    _, result = prepared
    ds = _read(result.root)
    train = load_split(result.root)["train"]
    stats = json.loads((result.root / "meta" / "stats.json").read_text())
    data = ds.hf_dataset.with_format("numpy")
    episodes = np.asarray(data["episode_index"])
    state = np.stack(data["observation.state"])
    in_train = np.isin(episodes, train)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state[in_train].mean(0), rtol=1e-5)
    assert not np.allclose(stats["observation.state"]["mean"], state.mean(0))  # all episodes differ
    flow = np.stack(data[FLOW_FEATURES["tactile_left"]])[in_train]
    flow_mean = np.asarray(stats[FLOW_FEATURES["tactile_left"]]["mean"])
    assert flow_mean.shape == (2, 1, 1)  # per channel: magnitude, angle
    np.testing.assert_allclose(flow_mean[:, 0, 0], flow.mean(axis=(0, 2, 3)), rtol=1e-4)
    assert stats["observation.state"]["count"] == [in_train.sum()]


def test_existing_output_is_refused_then_overwritten(prepared, tmp_path):
    recorded, result = prepared
    with pytest.raises(DenseTactError, match="--overwrite=true"):
        prepare(
            PrepareConfig(
                DatasetRef("local/rec", recorded), flow_method=METHOD, num_workers=1, progress=False
            )
        )
    out = tmp_path / "again"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(DenseTactError, match="not a LeRobot dataset"):  # never delete a foreign folder
        prepare(
            PrepareConfig(
                DatasetRef("local/rec", recorded),
                PreparedDatasetRef(root=out),
                flow_method=METHOD,
                overwrite=True,
                num_workers=1,
            )
        )
    assert (out / "notes.txt").exists()


def test_missing_root_and_unknown_method(tmp_path):
    with pytest.raises(DenseTactError, match="does not exist.*--dataset.root"):
        prepare(PrepareConfig(DatasetRef("local/nothing", tmp_path / "nothing")))
    with pytest.raises(DenseTactError, match="farneback_half"):
        prepare(PrepareConfig(DatasetRef("local/nothing", tmp_path / "nothing"), flow_method="optical_magic"))


def test_ctrl_c_during_the_flow_leaves_no_half_dataset_and_no_traceback(
    prepared, tmp_path, monkeypatch, capsys
):
    """Ctrl-C lands as KeyboardInterrupt wherever the main process is: here in the third frame pair's flow.
    The half-written output goes, the recording stays as it was, and the command exits 130 with one line."""
    from lerobot_densetact.cli.prepare import main
    from lerobot_densetact.tactile.flow import FlowComputer

    recorded, _ = prepared
    before = {p: p.stat().st_mtime_ns for p in recorded.rglob("*")}
    dense, calls = FlowComputer.dense, []

    def interrupted(self, *args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return dense(self, *args)

    monkeypatch.setattr(FlowComputer, "dense", interrupted)
    out = tmp_path / "out"
    argv = ["--dataset.repo_id=local/rec", f"--dataset.root={recorded}", f"--output.root={out}"]
    assert main([*argv, f"--flow_method={METHOD}", "--num_workers=1", "--progress=false"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "densetact prepare: interrupted"
    assert not out.exists()
    assert {p: p.stat().st_mtime_ns for p in recorded.rglob("*")} == before


@pytest.mark.lerobot_api  # LeRobotDataset.resume, which appends to a finalised dataset
@pytest.mark.slow
def test_a_stopped_prepare_keeps_its_episodes_and_resume_finishes_it_as_one_run_would(
    prepared, tmp_path, monkeypatch, capsys, caplog
):
    """Ctrl-C in the sixth episode's flow keeps the five written, which nothing trains on; the same command
    with --resume=true computes the flow of the other seven only and writes what one whole run writes."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_densetact.cli.prepare import main
    from lerobot_densetact.data.prepare import FLOW_META_PATH, PROGRESS_PATH
    from lerobot_densetact.policies.layer_classifier import LayerClassifierConfig, LayerClassifierPolicy
    from lerobot_densetact.tactile.flow import FlowComputer

    recorded, whole = prepared
    dense, calls = FlowComputer.dense, []
    pairs_per_episode = len(IMAGE_KEYS) * (FRAMES - 1)
    stop = [5 * pairs_per_episode + 3]

    def counted(self, *args):
        calls.append(1)
        if len(calls) == stop[0]:
            raise KeyboardInterrupt
        return dense(self, *args)

    monkeypatch.setattr(FlowComputer, "dense", counted)
    out = tmp_path / "out"
    argv = [
        "--dataset.repo_id=local/rec",
        f"--dataset.root={recorded}",
        "--output.repo_id=local/rec_flow",
        f"--output.root={out}",
        f"--flow_method={METHOD}",
        "--num_workers=1",
        "--progress=false",
    ]
    assert main(argv) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == "densetact prepare: interrupted"
    assert "Kept the 5 of 12 episodes" in caplog.text and "--resume=true" in caplog.text
    assert LeRobotDatasetMetadata("local/rec_flow", root=out).total_episodes == 5
    lines = [json.loads(line) for line in (out / PROGRESS_PATH).read_text().splitlines()]
    assert len(lines) == 1 + 5 + 1 and list(lines[-1]) == ["run_seconds"]  # the run, its episodes, its time
    stopped_run_s = lines[-1]["run_seconds"]
    assert not (out / FLOW_META_PATH).exists() and not (out / "meta" / "split.json").exists()
    with pytest.raises(DenseTactError, match="unfinished `densetact prepare` \\(5 of 12 episodes"):
        LayerClassifierPolicy(LayerClassifierConfig(device="cpu"), dataset_meta=LeRobotDatasetMetadata("local/rec_flow", root=out))  # fmt: skip
    # A new run does not silently replace it, nor does a resume with another method.
    for extra, message in [([], "--resume=true to finish it"), (["--resume=true", "--flow_method=farneback_half"], "with method farneback_quarter, not")]:  # fmt: skip
        with pytest.raises(SystemExit) as info:
            main([*argv, *extra])
        assert info.value.code == 2 and message in capsys.readouterr().err

    with pytest.raises(DenseTactError, match="give one of them"):
        PrepareConfig(DatasetRef("local/rec", recorded), resume=True, overwrite=True)
    calls.clear()
    stop[0] = 0
    assert main([*argv, "--resume=true"]) == 0
    assert len(calls) == 7 * pairs_per_episode  # the five kept episodes' flow is not computed again
    assert not (out / PROGRESS_PATH).exists()

    def table(root):
        return pa.concat_tables(
            pq.read_table(f) for f in sorted((root / "data").rglob("*.parquet"))
        ).to_pydict()

    assert table(out) == table(whole.root)
    for name in ("meta/stats.json", "meta/split.json"):
        assert json.loads((out / name).read_text()) == json.loads((whole.root / name).read_text()), name
    flow_json, whole_json = (json.loads((r / FLOW_META_PATH).read_text()) for r in (out, whole.root))
    assert {**flow_json, "seconds": 0} == {**whole_json, "seconds": 0}
    assert flow_json["seconds"] > stopped_run_s > 0  # both runs' time


@pytest.mark.slow
def test_a_prepare_in_the_background_stopped_by_sigterm_keeps_its_episodes(prepared, tmp_path):
    """A job started with `&` or nohup ignores Ctrl-C; SIGTERM (kill, a scheduler) stops it as Ctrl-C would.
    The command runs as a user types it, in a process of its own, with SIGINT ignored as in the background."""
    import signal
    import subprocess
    import sys
    import time

    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_densetact.data.prepare import PROGRESS_PATH

    recorded, _ = prepared
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "lerobot_densetact.cli.main", "prepare", "--dataset.repo_id=local/rec",
           f"--dataset.root={recorded}", "--output.repo_id=local/rec_flow", f"--output.root={out}",
           "--flow_method=farneback", "--num_workers=1", "--progress=false"]  # fmt: skip
    log = tmp_path / "stderr.log"
    with open(log, "w") as stderr:  # a file, not a pipe: nothing blocks on a full buffer
        proc = subprocess.Popen(
            cmd, stderr=stderr, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)
        )
    progress, deadline = out / PROGRESS_PATH, time.monotonic() + 120
    while not (progress.is_file() and len(progress.read_text().splitlines()) >= 2):  # one episode written
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)  # ignored, as in the background
    time.sleep(0.5)
    assert proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    err = log.read_text()
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1] == "densetact prepare: terminated (SIGTERM)"
    kept = sum('"episode"' in line for line in progress.read_text().splitlines())
    assert f"Kept the {kept} of 12 episodes" in err and 1 <= kept < 12
    assert LeRobotDatasetMetadata("local/rec_flow", root=out).total_episodes == kept


def test_the_progress_file_survives_a_cut_last_line_and_names_a_broken_one(tmp_path):
    from lerobot_densetact.data.prepare import PROGRESS_PATH, Progress

    (tmp_path / "meta").mkdir()
    stats = {"observation.flow.tactile_left": {"mean": np.array([[[1.0]], [[2.0]]]), "count": np.array([9])}}
    progress = Progress("/data/rec", 3, METHOD)
    progress.start(tmp_path)
    progress.add(tmp_path, 0, stats, {"left": [128, 96]})
    progress.add(tmp_path, 2, stats, {"left": [128, 96]})
    back = Progress.read(tmp_path)
    assert (back.source_root, back.source_episodes, back.method) == ("/data/rec", 3, METHOD)
    assert sorted(back.flow_stats) == [0, 2] and back.frame_sizes[2] == {"left": [128, 96]}
    np.testing.assert_array_equal(
        back.flow_stats[2]["observation.flow.tactile_left"]["mean"], [[[1.0]], [[2.0]]]
    )

    path = tmp_path / PROGRESS_PATH
    text = path.read_text()
    path.write_text(text[: len(text) - 20])  # a kill in the middle of the last episode's line
    assert sorted(Progress.read(tmp_path).flow_stats) == [0]
    lines = text.splitlines()
    path.write_text("\n".join([lines[0], "{not json", lines[2]]) + "\n")
    with pytest.raises(DenseTactError, match="line 2, is not JSON.*--overwrite=true"):
        Progress.read(tmp_path)
    path.write_text("")
    with pytest.raises(DenseTactError, match="does not name the run"):
        Progress.read(tmp_path)


def test_dataset_without_tactile_cameras_lists_its_features(tmp_path):
    from lerobot.datasets import LeRobotDataset

    features = {"observation.state": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]}}
    ds = LeRobotDataset.create(
        "local/plain", fps=10, root=tmp_path / "plain", features=features, use_videos=False
    )
    for _ in range(2):
        ds.add_frame({"observation.state": np.zeros(3, np.float32), "task": format_task("cloth", 1)})
    ds.save_episode()
    ds.finalize()
    with pytest.raises(DenseTactError) as info:
        prepare(PrepareConfig(DatasetRef("local/plain", tmp_path / "plain")))
    assert "observation.images.tactile_left" in str(info.value) and "observation.state" in str(info.value)


def test_bad_task_names_episode_and_format_and_image_datasets_work(tmp_path):
    rec = make_recorded_dataset(
        tmp_path / "img",
        labels=[("cloth", 0), ("cloth", 1)],
        frames=3,
        video=False,
        task_override={1: "two layers"},
    )
    with pytest.raises(DenseTactError) as info:
        prepare(PrepareConfig(DatasetRef("local/img", rec), num_workers=1, progress=False))
    assert "episode 1" in str(info.value) and repr(format_task("cloth", 2)) in str(info.value)
    assert not (tmp_path / "img_flow").exists()
    ok = make_recorded_dataset(tmp_path / "img2", labels=[("paper", 0), ("paper", 3)], frames=3, video=False)
    result = prepare(
        PrepareConfig(DatasetRef("local/img2", ok), flow_method=METHOD, num_workers=1, progress=False)
    )
    ds = _read(result.root, "local/img2_flow")
    assert ds.num_frames == 6 and ds[1][FLOW_FEATURES["tactile_right"]][0].mean() > 0.3


def test_cli_reports_errors_with_the_fix(tmp_path, capsys):
    from lerobot_densetact.cli.prepare import main

    with pytest.raises(SystemExit) as info:
        main(["--dataset.repo_id=local/x", f"--dataset.root={tmp_path / 'x'}"])
    assert info.value.code == 2 and "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["--dataset.repo_id=local/x", "--flow_method=nope"])
    assert info.value.code == 2 and "farneback" in capsys.readouterr().err


def test_image_keys_match_the_contract():
    assert IMAGE_KEYS == {
        "tactile_left": "observation.images.tactile_left",
        "tactile_right": "observation.images.tactile_right",
    }


@pytest.mark.lerobot_api
def test_data_files_are_zstd_and_the_fast_reader_returns_the_same_windows(prepared):
    import pyarrow.parquet as pq
    import torch

    from lerobot_densetact.data.reader import use_fast_reader

    _, result = prepared
    files = sorted((result.root / "data").glob("*/*.parquet"))
    meta = pq.ParquetFile(files[0]).metadata
    assert meta.row_group(0).column(0).compression == "ZSTD"
    assert meta.num_row_groups == len(LABELS)  # one row group per episode, as LeRobot writes them
    keys = [*FLOW_FEATURES.values(), "observation.state", "action"]
    deltas = [-(4 - i) / 10 for i in range(5)]
    slow = _read(result.root, delta_timestamps={k: deltas for k in keys})
    fast = _read(result.root, delta_timestamps={k: deltas for k in keys})
    use_fast_reader(fast)
    for idx in (0, 13):
        a, b = slow[idx], fast[idx]
        assert sorted(a) == sorted(b)
        for key, value in a.items():
            if isinstance(value, torch.Tensor):
                assert value.dtype == b[key].dtype and torch.equal(value, b[key]), key
            else:
                assert value == b[key], key
    assert b[FLOW_FEATURES["tactile_left"]].shape == (5, *FLOW_SHAPE)


@pytest.mark.lerobot_api
def test_install_fast_reader_applies_to_datasets_opened_later(prepared, monkeypatch):
    from lerobot.datasets.dataset_reader import DatasetReader

    from lerobot_densetact.data.reader import FAST_FORMAT, install_fast_reader

    monkeypatch.setattr(DatasetReader, "_load_hf_dataset", DatasetReader._load_hf_dataset)  # restored after
    install_fast_reader()
    install_fast_reader()  # idempotent
    recorded, result = prepared
    assert _read(result.root).hf_dataset.format["type"] == FAST_FORMAT
    video_ds = _read(recorded, "local/rec")  # a recorded dataset (no flow features) keeps LeRobot's reader
    assert video_ds.hf_dataset.format["type"] != FAST_FORMAT
    assert video_ds[3][IMAGE_KEYS["tactile_left"]].shape == (3, 96, 128)


@pytest.mark.lerobot_api
@pytest.mark.slow
def test_fast_reader_works_in_spawned_dataloader_workers(prepared):
    """lerobot-train's DataLoader workers are spawned: they unpickle the dataset without the plugin."""
    import torch

    import lerobot_robot_densetact  # noqa: F401  (what LeRobot's plugin discovery imports)
    from lerobot_densetact.data.reader import FAST_FORMAT

    _, result = prepared
    dataset = _read(result.root, delta_timestamps={FLOW_FEATURES["tactile_left"]: [0.0, 0.1, 0.2]})
    assert dataset.hf_dataset.format["type"] == FAST_FORMAT  # installed when the plugin was imported
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=2, num_workers=1, multiprocessing_context="spawn"
    )
    batch = next(iter(loader))
    assert batch[FLOW_FEATURES["tactile_left"]].shape == (2, 3, *FLOW_SHAPE)
    torch.testing.assert_close(
        batch[FLOW_FEATURES["tactile_left"]][0], dataset[0][FLOW_FEATURES["tactile_left"]]
    )


def test_what_is_not_a_recording_is_named(prepared, tmp_path):
    from fixtures.recorded import recorded_features
    from lerobot.datasets import LeRobotDataset

    _, result = prepared
    with pytest.raises(DenseTactError, match="already prepared.*train on it directly"):
        prepare(
            PrepareConfig(
                DatasetRef("local/rec_flow", result.root), output=PreparedDatasetRef(root=tmp_path / "o")
            )
        )
    empty = LeRobotDataset.create(
        "local/empty", fps=10, root=tmp_path / "empty", features=recorded_features()
    )
    empty.finalize()  # what a lerobot-record stopped before its first episode leaves
    with pytest.raises(DenseTactError, match="no saved episode"):
        prepare(PrepareConfig(DatasetRef("local/empty", tmp_path / "empty")))


@pytest.mark.slow
def test_mixed_materials_and_classes_too_small_to_test_are_warned_about(tmp_path, caplog):
    labels = [("cloth", 0), ("paper", 1), ("cloth", 1), ("cloth", 1)]
    rec = make_recorded_dataset(tmp_path / "mixed", labels=labels, frames=3, video=False)
    with caplog.at_level("WARNING"):
        result = prepare(
            PrepareConfig(DatasetRef("local/mixed", rec), flow_method=METHOD, num_workers=1, progress=False)
        )
    assert "mixes materials ['cloth', 'paper']" in caplog.text
    assert "0 layers: 1" in caplog.text and "1 layers: 3" not in caplog.text
    assert len(result.split["test"]) == 1 and result.split["test"][0] in (1, 2, 3)  # one of class 1's three


def _set_values(root, episode, frames, columns, value, key="observation.state"):
    """Overwrite ``key[columns]`` of ``episode``'s ``frames`` in the recorded dataset's parquet files."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from lerobot_densetact.data.reader import column_to_numpy

    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        rows = (table.column("episode_index").to_numpy() == episode) & np.isin(
            table.column("frame_index").to_numpy(), frames
        )
        if rows.any():
            values = column_to_numpy(table.column(key))
            values[np.ix_(rows, columns)] = value
            index = table.schema.get_field_index(key)
            column = pa.array(list(values), type=table.schema.field(key).type)
            pq.write_table(table.set_column(index, table.schema.field(key), column), path)


@pytest.mark.slow
def test_leading_nan_joints_of_a_recording_are_held_said_per_episode_and_never_reach_the_dataset(
    tmp_path, caplog
):
    labels = [("cloth", k) for k in range(4)]
    rec = make_recorded_dataset(tmp_path / "rec", labels=labels, frames=5, width=64, height=48, video=False)
    joints = list(range(4))  # the <joint>.pos entries of observation.state, and the action
    _set_values(rec, 3, [0, 1], joints, np.nan)
    _set_values(rec, 3, [0, 1], joints, np.nan, key="action")
    with caplog.at_level("WARNING"):
        result = prepare(
            PrepareConfig(DatasetRef("local/rec", rec), flow_method=METHOD, num_workers=1, progress=False)
        )
    assert f"{rec}, episode 3: frames 0-1 had no finite joint positions" in caplog.text
    assert result.held == {3: 2}
    from lerobot_densetact.data.reader import EpisodeReader

    episode = EpisodeReader(result.root, ["observation.state", "action"]).episode(3)
    state, action = episode["observation.state"], episode["action"]
    assert np.isfinite(state).all() and np.isfinite(action).all()
    assert np.array_equal(state[:2, :4], np.repeat(state[2:3, :4], 2, axis=0))
    assert np.array_equal(state[:, 4:], np.full((5, 10), 3 + np.arange(5)[:, None] / 100, np.float32))
    assert load_flow_metadata(result.root)["joints_held"]["episodes"] == {"3": 2}
    stats = json.loads((result.root / "meta" / "stats.json").read_text())
    assert np.isfinite(stats["observation.state"]["mean"]).all()


@pytest.mark.parametrize(
    ("key", "frame", "column", "named"),
    [
        ("observation.state", 3, 1, "left_distal.pos"),  # a joint after finite frames
        ("observation.state", 0, 9, "tactile_left.fy"),  # not a joint: never repaired
        ("action", 2, 0, "left_proximal.pos"),
    ],
)
def test_what_cannot_be_repaired_is_refused_naming_file_episode_and_frame(
    tmp_path, capsys, key, frame, column, named
):
    from lerobot_densetact.cli.prepare import main

    rec = make_recorded_dataset(
        tmp_path / "rec", labels=[("cloth", 1)] * 3, frames=5, width=64, height=48, video=False
    )
    _set_values(rec, 2, [frame], [column], np.nan, key=key)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as info:
        main(
            [
                "--dataset.repo_id=local/rec",
                f"--dataset.root={rec}",
                f"--output.root={out}",
                f"--flow_method={METHOD}",
            ]
        )
    err = capsys.readouterr().err
    assert info.value.code == 2
    assert f"{rec / 'data'}" in err and f"episode 2, {key}, frame {frame}: {named} is nan" in err
    assert "lerobot-edit-dataset" in err and not out.exists()


def test_a_recording_the_plugin_makes_holds_no_nan_joint(layer_recording):
    """The gripper reads Present_Position from the motors every frame, and `densetact simulate` records
    through the same driver: the joints are numbers from the first frame on."""
    from lerobot.datasets import LeRobotDatasetMetadata

    from lerobot_densetact.data.checks import recorded_joint_repairs
    from lerobot_densetact.data.reader import EpisodeReader

    meta = LeRobotDatasetMetadata("local/layer_sim", root=layer_recording)
    assert recorded_joint_repairs(meta, layer_recording) == {}
    reader = EpisodeReader(layer_recording, ["observation.state", "action"])
    for ep in range(meta.total_episodes):
        episode = reader.episode(ep)
        assert all(np.isfinite(v).all() for v in episode.values()), ep


@pytest.mark.slow
def test_prepare_can_split_by_the_papers_rule(tmp_path):
    rec = make_recorded_dataset(
        tmp_path / "rec", labels=[("cloth", 0)] * 10 + [("cloth", 1)] * 4, frames=2, width=64, height=48,
        video=False,
    )  # fmt: skip
    result = prepare(
        PrepareConfig(
            DatasetRef("local/rec", rec),
            flow_method=METHOD,
            num_workers=1,
            progress=False,
            split_rule="paper",
        )
    )
    split = load_split(result.root)
    assert split["rule"] == "paper" and split["by_class"]["0"]["test"] == [8, 9]
    assert split["by_class"]["1"] == {"train": [10, 11], "val": [12], "test": [13]}
    with pytest.raises(DenseTactError, match="--split_rule"):
        PrepareConfig(DatasetRef("local/rec", rec), split_rule="random")


def test_workers_run_at_most_ahead_of_the_writer():
    """Flows the writer has not taken yet are bounded: Executor.map would run every job while it writes."""
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor

    from lerobot_densetact.data.prepare import bounded_map

    lock, started = threading.Lock(), []

    def job(i):
        with lock:
            started.append(i)
        return i * i

    consumed, most_ahead = [], 0
    with ThreadPoolExecutor(2) as pool:
        for result in bounded_map(pool, job, range(20), ahead=4):
            consumed.append(result)
            time.sleep(0.01)  # the writer is slower than the workers
            with lock:
                most_ahead = max(most_ahead, len(started) - len(consumed))
    assert consumed == [i * i for i in range(20)]  # all of them, in order
    assert most_ahead <= 4
    with pytest.raises(ValueError, match="ahead"):
        next(bounded_map(None, job, range(3), ahead=0))
