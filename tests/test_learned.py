"""The learned pipelines end to end on a small simulated drive: features cached by the stages,
a short training that lowers the validation loss, the checkpoint used by the dl_pe, fusion and
odometry stages, an untrained head falling back to ICP exactly, weights in the cache key, and
unsafe or mismatched checkpoints refused with one line."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

import inaf_batch
from inaf_batch.errors import ConfigError, InputError
from inaf_batch.nn.bundle import LearnedOdometry, load_learned
from inaf_batch.sim.sensor import Hdl64Config
from inaf_batch.simulate import simulate
from inaf_batch.engine.tables import poses_column
from inaf_batch.train.odometry import RecipeConfig, build_model, load_drive, model_config, parse_sequences, train_pipeline
from inaf_batch.train.trainer import TrainConfig

FRAMES = 32
START = 20  # kitti:07 stands still until about frame 20: the drives start moving
WINDOW = 4
SENSOR = Hdl64Config(azimuth_steps=1000)  # half the HDL-64's columns: half the simulation and ICP, the same 64 x 360 images
pytestmark = pytest.mark.slow  # the module trains on simulated drives: its fixtures take a minute


@pytest.fixture(scope="module")
def drive_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    for sequence, seed in (("00", 1), ("01", 2)):
        simulate("kitti:07", root, frames=f"{START}:{START + FRAMES}", fmt="kitti", seed=seed, sequence=sequence, sensor=SENSOR)
    return root


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def trained(drive_root, cache, tmp_path_factory):
    """dl_pe then direct, a few epochs each on both short drives."""
    out = tmp_path_factory.mktemp("train")
    config = TrainConfig(batch_size=4, max_epochs=2, patience=10, learning_rate=3e-4)
    recipe = RecipeConfig(window=WINDOW)
    dl = train_pipeline("dl_pe", drive_root, ["00", "01"], out / "dl_pe", cache_dir=cache, train_config=config, recipe_config=recipe, progress=False)
    direct = train_pipeline("direct", drive_root, ["00", "01"], out / "direct", cache_dir=cache, train_config=config, recipe_config=recipe,
                            encoder=dl.checkpoint, progress=False)
    return dl, direct


def test_sequences_are_parsed():
    assert parse_sequences("00-02,05") == ["00", "01", "02", "05"]
    assert parse_sequences("9") == ["09"]
    with pytest.raises(ConfigError):
        parse_sequences("zero-eight")


def test_training_lowers_the_validation_loss(trained):
    for run in trained:
        history = run.result.history
        assert run.result.best_val_loss == min(h["val_loss"] for h in history)  # the kept checkpoint is the best epoch's
        assert run.checkpoint.is_file() and (run.checkpoint.parent / "loss_curve.png").is_file()
    dl, _ = trained
    # the image-only model's matches and solve improve on their random start
    assert dl.result.best_epoch > 1 and dl.result.best_val_loss < dl.result.history[0]["val_loss"]


def test_the_same_seed_trains_the_same_tensors(drive_root, cache, tmp_path):
    """The net's initial weights come from --seed too (torch seeds itself at random per process)."""
    from inaf_batch.nn.bundle import tensor_digest

    def net_digest(seed: int, name: str) -> str:
        config = TrainConfig(batch_size=4, max_epochs=1, patience=10, seed=seed)
        run = train_pipeline("icp_qe", drive_root, ["00", "01"], tmp_path / name, cache_dir=cache, train_config=config,
                             recipe_config=RecipeConfig(window=WINDOW), progress=False)
        return tensor_digest(load_learned(run.checkpoint).net)

    torch.manual_seed(123)  # whatever ran before in this process
    first = net_digest(0, "a")
    torch.rand(7)
    assert net_digest(0, "b") == first
    assert net_digest(1, "c") != first


def test_targets_are_lidar_frame_motions(drive_root, cache):
    drive = load_drive(drive_root, "00", cache, with_images=True)
    assert drive.images is not None and drive.images.shape == (FRAMES, 8, 64, 360)
    step = np.linalg.norm(drive.target[1:, :3, 3], axis=1)
    icp = np.linalg.norm(drive.icp_relative[1:, :3, 3], axis=1)
    assert np.median(np.abs(step - icp)) < 0.05  # ICP agrees with the ground truth's steps
    # against the poses file, by hand: LiDAR poses Tr^-1 P Tr, motions inv(L[t-1]) L[t]
    from inaf_batch.sources.kitti import read_calib

    rows = np.loadtxt(drive_root / "poses" / "00.txt").reshape(-1, 3, 4)
    camera = np.tile(np.eye(4), (len(rows), 1, 1))
    camera[:, :3] = rows
    tr = read_calib(drive_root / "sequences" / "00" / "calib.txt")
    lidar = np.linalg.inv(tr) @ camera @ tr
    np.testing.assert_allclose(drive.target[1:], np.linalg.inv(lidar[:-1]) @ lidar[1:], atol=1e-6)  # the source re-orthonormalises


def test_learned_pipelines_run_from_the_checkpoint(trained, drive_root, cache, tmp_path):
    dl, direct = trained
    for name, run in (("dl_pe", dl), ("direct", direct)):
        weights = str(run.checkpoint)
        result = inaf_batch.run(drive_root, sequence="00", pipeline=name, out=tmp_path / name, cache_dir=cache,
                                overrides={"dl_pe.weights": weights, "fusion.weights": weights})
        assert result.metrics is not None and np.isfinite(result.metrics["ate_rmse_m"])
        stages = [r.name for r in result.records]
        assert stages[-3:] == ["fusion", "odometry", "metrics"]
    assert (tmp_path / "direct" / "trajectory_kitti.txt").is_file()


def test_dl_pe_head_trains_on_its_frozen_encoder(trained, drive_root, cache, tmp_path):
    """`train --pipeline dl_pe --encoder PT`: the encoder's tensors stay exactly as they were, the
    LSTM head (zero before) learns a correction, and the dl_pe pipeline runs with the result."""
    dl, _ = trained
    config = TrainConfig(batch_size=4, max_epochs=3, patience=10, learning_rate=1e-3)
    head = train_pipeline("dl_pe", drive_root, ["00"], tmp_path / "head", cache_dir=cache, train_config=config,
                          recipe_config=RecipeConfig(window=WINDOW), encoder=dl.checkpoint, val_sequences=["01"], progress=False)
    before, after = load_learned(dl.checkpoint), load_learned(head.checkpoint)
    assert after.encoder_digest == before.encoder_digest
    frozen = before.encoder.state_dict()
    assert all(torch.equal(value, frozen[name]) for name, value in after.encoder.state_dict().items())
    assert not torch.equal(after.net.head.out.weight, before.net.head.out.weight)
    assert head.result.best_val_loss == min(h["val_loss"] for h in head.result.history)
    assert after.meta["encoder_from"] == before.sha256
    trajectories = {}
    for name, weights in (("solve", dl.checkpoint), ("head", head.checkpoint)):
        result = inaf_batch.run(drive_root, sequence="01", pipeline="dl_pe", out=tmp_path / name, cache_dir=cache,
                                overrides={"dl_pe.weights": str(dl.checkpoint), "fusion.weights": str(weights)})
        assert result.metrics is not None and np.isfinite(result.metrics["ate_rmse_m"])
        trajectories[name] = np.loadtxt(tmp_path / name / "trajectory_kitti.txt")
    assert not np.allclose(trajectories["solve"], trajectories["head"])  # the trained head corrects the solve's motion


def test_an_untrained_head_falls_back_to_icp_exactly(drive_root, cache, tmp_path):
    drive = load_drive(drive_root, "00", cache, with_images=False)
    model = build_model("icp_qe", [drive])  # zero-initialised output layer
    path = tmp_path / "untrained.pt"
    model.save(path, {"note": "untrained"})
    result = inaf_batch.run(drive_root, sequence="00", pipeline="icp_qe", out=tmp_path / "out", cache_dir=cache,
                            overrides={"fusion.weights": str(path)})
    from inaf_batch.engine.cache import CacheStore

    store = CacheStore(cache)
    keys = {r.name: r.key for r in result.records}
    learned = poses_column(store.lookup("fusion", keys["fusion"]).read_table(), "relative")
    icp = poses_column(store.lookup("icp_qe", keys["icp_qe"]).read_table(), "relative")
    np.testing.assert_array_equal(learned, icp)


def test_weights_are_part_of_the_key(trained, drive_root, cache):
    dl, direct = trained
    keys = {}
    for label, run in (("dl", dl), ("direct", direct)):
        planned, _, _, _ = inaf_batch.plan_run(drive_root, sequence="00", pipeline="direct", cache_dir=cache,
                                               overrides={"dl_pe.weights": str(run.checkpoint), "fusion.weights": str(direct.checkpoint)})
        keys[label] = {p.stage.name: p.key for p in planned}
    assert keys["dl"]["icp_qe"] == keys["direct"]["icp_qe"] and keys["dl"]["range_image"] == keys["direct"]["range_image"]
    # direct's encoder is dl_pe's, frozen: the same tensors give the same dl_pe key
    assert keys["dl"]["dl_pe"] == keys["direct"]["dl_pe"]
    assert load_learned(dl.checkpoint).encoder_digest == load_learned(direct.checkpoint).encoder_digest


def test_mismatched_range_images_are_refused(trained, drive_root, cache, tmp_path):
    _, direct = trained
    weights = str(direct.checkpoint)
    with pytest.raises(ConfigError, match="trained on range images"):
        inaf_batch.run(drive_root, sequence="00", pipeline="direct", out=tmp_path / "o", cache_dir=cache,
                       overrides={"dl_pe.weights": weights, "fusion.weights": weights, "range_image.width": 180})


def test_an_unsafe_checkpoint_is_refused_with_one_line(drive_root, cache, tmp_path):
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    path = tmp_path / "evil.pt"
    path.write_bytes(pickle.dumps({"format": "inaf-batch-checkpoint", "state": Evil()}))
    with pytest.raises(InputError) as err:
        inaf_batch.run(drive_root, sequence="00", pipeline="icp_qe", out=tmp_path / "o", cache_dir=cache, overrides={"fusion.weights": str(path)})
    assert "evil.pt" in str(err.value) and "\n" not in str(err.value)
    assert not marker.exists()


def test_model_configs_of_the_recipes():
    assert model_config("icp_qe").branches == ("icp",) and model_config("icp_qe").base == "icp"
    assert model_config("dl_pe").base == "dl" and model_config("dl_pe").range_encoder == "flow"
    assert model_config("direct").branches == ("icp", "dl")
    model = LearnedOdometry.create(model_config("icp_qe"))
    assert model.encoder is None and model.encoder_digest is None
    out = model.net(torch.zeros(1, 3, 18), None, torch.eye(4, dtype=torch.float64).expand(1, 3, 4, 4))
    assert torch.equal(out.relative, torch.eye(4, dtype=torch.float64).expand(1, 3, 4, 4))


def test_train_command_trains_resumes_and_reports(drive_root, cache, tmp_path):
    from click.testing import CliRunner

    from inaf_batch.cli import main

    args = ["train", "--data", str(drive_root), "--train", "00", "--pipeline", "icp_qe", "--out", str(tmp_path / "t"),
            "--cache-dir", str(cache), "--window", "4", "--epochs", "2", "--batch-size", "4"]
    first = CliRunner().invoke(main, args)
    assert first.exit_code == 0, first.output
    assert "validation, per pair" in first.output and (tmp_path / "t" / "icp_qe.pt").is_file()
    again = CliRunner().invoke(main, args[:-4] + ["--epochs", "3", "--batch-size", "4"])  # resumes: one more epoch
    assert again.exit_code == 0, again.output
    assert "of 3" in again.output


def test_train_command_validates_on_drives_of_their_own(drive_root, cache, tmp_path):
    from click.testing import CliRunner

    from inaf_batch.cli import main
    from inaf_batch.nn.bundle import load_learned

    out = tmp_path / "t"
    args = ["train", "--data", str(drive_root), "--train", "00", "--pipeline", "icp_qe", "--out", str(out),
            "--cache-dir", str(cache), "--window", "4", "--epochs", "2", "--batch-size", "4"]
    result = CliRunner().invoke(main, [*args, "--val", "01"])
    assert result.exit_code == 0, result.output
    split = json.loads((out / "split.json").read_text())
    windows = (FRAMES - 1) // 4  # per drive: 00's windows come first, then 01's
    assert split["given"] and split["train"] == list(range(windows)) and split["val"] == list(range(windows, 2 * windows))
    assert json.loads((out / "validation.json").read_text())["pairs"] == windows * 4
    assert load_learned(out / "icp_qe.pt").meta["val_sequences"] == ["01"]
    both = CliRunner().invoke(main, [*args, "--val", "00"])
    assert both.exit_code == 2 and "both trained and validated on" in both.output


def test_train_command_on_a_missing_sequence_is_one_line(drive_root, tmp_path):
    from click.testing import CliRunner

    from inaf_batch.cli import main

    result = CliRunner().invoke(main, ["train", "--data", str(drive_root), "--train", "05", "--pipeline", "icp_qe", "--out", str(tmp_path / "t")])
    assert result.exit_code == 2
    assert "05" in result.output and len(result.output.strip().splitlines()) == 1


def test_train_command_refuses_an_encoder_it_cannot_use(drive_root, cache, tmp_path):
    from click.testing import CliRunner

    from inaf_batch.cli import main
    from inaf_batch.weights import resolve

    args = ["train", "--data", str(drive_root), "--train", "00", "--out", str(tmp_path / "t"), "--cache-dir", str(cache)]
    for recipe, encoder, says in (("dl_pe", "icp_qe", "has no DL-PE image encoder"), ("direct", "icp_qe", "has no DL-PE image encoder"),
                                  ("icp_qe", "dl_pe", "icp_qe has no image branch")):
        result = CliRunner().invoke(main, [*args, "--pipeline", recipe, "--encoder", str(resolve(encoder))])
        assert result.exit_code == 2 and says in result.output, result.output
        assert len(result.output.strip().splitlines()) == 1
    for recipe, weight in (("direct", "1"), ("inaf", "-1")):  # only INAF's motion gate mixes the branches
        result = CliRunner().invoke(main, [*args, "--pipeline", recipe, "--base-weight", weight])
        assert result.exit_code == 2 and "--base-weight" in result.output, result.output
        assert len(result.output.strip().splitlines()) == 1


def test_tune_command_runs_a_small_hyperband_search(drive_root, cache, tmp_path):
    from click.testing import CliRunner

    from inaf_batch.cli import main

    out = tmp_path / "tune"
    result = CliRunner().invoke(main, ["tune", "--data", str(drive_root), "--train", "00,01", "--pipeline", "icp_qe", "--out", str(out),
                                       "--cache-dir", str(cache), "--window", "4", "--trials", "3", "--epochs", "3"])
    assert result.exit_code == 0, result.output
    assert "best of 3 trials" in result.output
    assert (out / "tune.md").is_file() and (out / "tune.json").is_file()


@pytest.fixture(scope="module")
def trained_inaf(trained, drive_root, cache, tmp_path_factory):
    """An INAF checkpoint trained briefly on drive 00, its head then made to react to the gate as
    a longer training makes it (two epochs leave the zero-initialised output layer near zero, and
    a head that ignores the gate gives the adaptation nothing to work with)."""
    dl, _ = trained
    out = tmp_path_factory.mktemp("inaf")
    config = TrainConfig(batch_size=4, max_epochs=2, patience=10, learning_rate=3e-4)
    run = train_pipeline("inaf", drive_root, ["00"], out / "inaf", cache_dir=cache, train_config=config,
                         recipe_config=RecipeConfig(window=WINDOW), encoder=dl.checkpoint, progress=False)
    model = load_learned(run.checkpoint)
    torch.manual_seed(0)
    with torch.no_grad():
        model.net.head.out.weight.normal_(0.0, 0.3)
    path = out / "inaf-reacting.pt"
    model.save(path, model.meta)
    return path


def test_inaf_pipeline_adapts_online_and_keeps_its_weights(trained_inaf, drive_root, cache, tmp_path):
    weights = str(trained_inaf)
    runs = {}
    for adapt in (True, False):
        result = inaf_batch.run(drive_root, sequence="01", pipeline="inaf", out=tmp_path / f"adapt-{adapt}", cache_dir=cache,
                                overrides={"dl_pe.weights": weights, "fusion.weights": weights, "fusion.adapt": adapt})
        runs[adapt] = result
    from inaf_batch.engine.cache import CacheStore

    store = CacheStore(cache)
    entries = {a: store.lookup("fusion", {r.name: r.key for r in run.records}["fusion"]) for a, run in runs.items()}
    summary = entries[True].meta["adaptation"]
    assert summary["adapted"] > 0 and summary["steps_kept"] > 0
    assert summary["mean_energy_after"] < summary["mean_energy_before"]  # on a drive it was not trained on
    assert "adaptation" not in entries[False].meta
    w = entries[True].read_table(columns=["weights"]).column("weights").to_pylist()
    # the branches' mean gates, then the motion gate's six shares (this INAF fuses the flow DL-PE)
    assert w[0] is None and all(len(row) == 8 and all(0 < v < 1 for v in row) for row in w[1:])


def test_adaptation_lowers_the_alignment_error_of_pairs_never_trained_on(trained_inaf, drive_root, cache):
    """Each pair of drive 01 (INAF trained on 00 only): the adapted gate's prediction aligns at
    least as well and better on some, the gate stays within its bound, and reset restores it."""
    from inaf_batch.nn.adapt import AdaptConfig, OnlineAdapter
    from inaf_batch.nn.losses import alignment_energy_torch, alignment_errors_torch
    from inaf_batch.engine.readers import iter_feedback
    from inaf_batch.train.odometry import encoder_features

    model = load_learned(trained_inaf)
    drive = load_drive(drive_root, "01", cache, with_images=True, with_errors=True)
    planned, _, store, _ = inaf_batch.plan_run(drive_root, sequence="01", pipeline="features", cache_dir=cache)
    alignment = store.lookup("alignment", {p.stage.name: p.key for p in planned}["alignment"])
    feedback = list(iter_feedback(alignment))
    theta = encoder_features(model, [drive])[0]
    config = AdaptConfig(steps=3)
    adapter = OnlineAdapter(list(model.net.fusion.gate_parameters()), config)
    results = []
    for t in range(1, FRAMES):
        overlap, pairs = feedback[t]
        if pairs is None:
            continue
        args = (torch.from_numpy(drive.icp_features[t : t + 1])[None], torch.from_numpy(theta[t : t + 1])[None],
                torch.from_numpy(drive.icp_relative[t : t + 1])[None])
        e = torch.from_numpy(drive.errors[t : t + 1])[None]

        def energy(args=args, e=e, pairs=pairs) -> torch.Tensor:
            return alignment_energy_torch(alignment_errors_torch(model.net(*args, errors=e).relative[0, 0], pairs))

        adapter.reset()
        result = adapter.adapt(energy, overlap)
        if not result.skipped:
            results.append(result)
            assert result.energy_after <= result.energy_before
            assert adapter.drift() <= config.max_drift + 1e-9
    better = [r for r in results if r.energy_after < r.energy_before]
    assert len(results) > FRAMES // 2 and better  # never worse, lower on some pairs (its effect size is small)
    adapter.reset()
    assert adapter.drift() == 0.0
    skipped = adapter.adapt(lambda: torch.zeros(()), overlap=0.1)
    assert skipped.skipped and adapter.drift() == 0.0


@pytest.mark.parametrize("pipeline", ["icp_qe", "dl_pe", "direct"])
def test_shipped_weights_run_on_real_scans(pipeline, kitti_copy, tmp_path):
    """The default pipelines with their shipped checkpoints, on real KITTI scans."""
    root = kitti_copy(6)
    result = inaf_batch.run(root, sequence="00", pipeline=pipeline, out=tmp_path / "out", cache_dir=tmp_path / "cache")
    assert result.metrics is not None and np.isfinite(result.metrics["ate_rmse_m"])
    poses = np.loadtxt(tmp_path / "out" / "trajectory_kitti.txt").reshape(-1, 3, 4)
    steps = np.linalg.norm(np.diff(poses[:, :, 3], axis=0), axis=1)
    assert ((steps > 0.3) & (steps < 1.5)).all()  # a car's motion, whatever the model learned


def test_shipped_weights_are_small_and_safe():
    from inaf_batch.weights import WEIGHTS_DIR, resolve

    files = sorted(WEIGHTS_DIR.glob("*.pt"))
    assert {f.stem for f in files} >= {"icp_qe", "dl_pe", "direct"}
    assert sum(f.stat().st_size for f in files) < 25e6
    for f in files:
        model = load_learned(resolve(f.stem))  # weights_only loading
        trained_on = model.meta["train_sequences"]
        assert model.meta["pipeline"] == f.stem and set(trained_on) >= {f"{i:02d}" for i in range(9)}
        assert not {"09", "10"} & set(trained_on)  # the test drives stay held out
    assert (WEIGHTS_DIR / "MODEL_CARD.md").is_file()


def test_ablate_command_writes_the_table_and_weight_plots(drive_root, cache, tmp_path):
    """Every method on one short drive with the shipped weights: one table, the paper beside it."""
    import json

    from click.testing import CliRunner

    from inaf_batch.cli import main

    out = tmp_path / "ablation"
    result = CliRunner().invoke(main, ["ablate", "--data", str(drive_root), "--test", "00", "--out", str(out), "--cache-dir", str(cache)])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "ablation.json").read_text())
    methods = ["ICP", "ICP-QE", "DL-PE", "direct", "attention", "INAF, no adaptation", "INAF"]
    assert list(report["rows"]) == [label for m in methods for label in (m, f"{m} + LC")]
    assert [row["loop_closure"] for row in report["rows"].values()] == [False, True] * len(methods)
    table = (out / "ablation.md").read_text()
    assert "101.23 / 31.32" in table and "| INAF | `inaf` |" in table and "| INAF + LC | `inaf` |" in table and "2.26 / 0.92" in table
    for row in report["rows"].values():
        assert row["sequences"]["00"]["ate_rmse_m"] is not None
    plots = sorted(p.parent.name for p in (out / "runs").glob("*/fusion_weights.png"))
    pipelines = {name.split("-")[0] for name in plots}
    assert {"inaf_nolc", "inaf_lc", "attention", "attention_lc"} <= pipelines
    assert not pipelines & {"icp", "icp_lc", "direct", "direct_lc"}  # no weights to plot there
