"""Training on a tiny subset: the losses move, runs are reproducible, resume is exact."""
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from caristudy.commands.deep import deep
from caristudy_common.errors import BadInput
from generators.deep.train import CHECKPOINT_NAME, LOSS_CSV, LOSS_PNG, MODEL_NAME, TrainConfig, Trainer
from generators.faces import default_face_set, write_mesh

TINY = 12


@pytest.fixture(scope="module")
def data():
    fs = default_face_set()
    return fs.vertices[:TINY], fs.caricatures.vertices[:TINY], fs.faces, fs.topology_key


def _trainer(data, seed=0, iterations=6):
    return Trainer(*data, seed=seed, config=TrainConfig(iterations=iterations, batch_size=4))


def _reconstruction(trainer) -> float:
    """Mean |x - G(x, E(x))| over the tiny set, both domains (normalised units)."""
    with torch.no_grad():
        total = 0.0
        for d, x in enumerate(trainer.data):
            s = trainer.nets.style_encoder(x, torch.full((len(x),), d, dtype=torch.long))
            total += float((trainer.nets.generator(x, s) - x).abs().mean())
    return total / 2


def _state(trainer):
    return {k: v.clone() for k, v in trainer.nets.state_dict().items()}


def _same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_few_iterations_reduce_the_reconstruction_loss(data):
    trainer = _trainer(data, iterations=20)
    # The generator starts close to the identity, where the adversarial term
    # first pushes the reconstruction error up; start instead from one whose
    # output layer is scaled up (displacements of ~2 normalised units) so that
    # there is an error for the full objective to remove.
    with torch.no_grad():
        trainer.nets.generator.out.linear.weight.mul_(30.0)
    before = _reconstruction(trainer)
    trainer.train(progress=False)
    after = _reconstruction(trainer)
    # Measured (issue 31) in 10 runs, torch.set_num_threads 1 / 2, OMP_NUM_THREADS 1 / 2 /
    # unset, cold and warm cache: before 1.8738217 (+-6e-8 between 1 and 2 threads), after
    # 0.8157977 (0.43537x), the training log's g_rec 1.7935532 -> 1.1963929 (0.66705x) in
    # every run (the comment's earlier "1.85 -> 0.65" is not reproduced on this machine).
    # Bounds: the measured ratios + 0.13-0.16 margin for other CPUs' BLAS / oneDNN kernels.
    assert before > 1.0
    assert after < 0.6 * before, (before, after)
    assert trainer.log[-1]["g_rec"] < 0.8 * trainer.log[0]["g_rec"], (trainer.log[0], trainer.log[-1])
    assert len(trainer.log) == 20 and all(np.isfinite(list(r.values())).all() for r in trainer.log)


def test_training_is_reproducible_by_seed(data):
    a, b, c = _trainer(data, seed=3), _trainer(data, seed=3), _trainer(data, seed=4)
    for t in (a, b, c):
        t.train(3, progress=False)
    assert _same(_state(a), _state(b))
    assert a.log == b.log
    assert not _same(_state(a), _state(c))


def test_checkpoint_resumes_to_the_same_state(data, tmp_path):
    straight = _trainer(data, seed=5, iterations=4)
    straight.train(progress=False)

    first = _trainer(data, seed=5, iterations=4)
    first.train(2, out_dir=tmp_path, progress=False)
    assert (tmp_path / CHECKPOINT_NAME).is_file()
    resumed = Trainer.resume(tmp_path, *data)
    assert resumed.iteration == 2
    resumed.train(out_dir=tmp_path, progress=False)
    assert resumed.iteration == 4
    assert _same(_state(straight), _state(resumed))
    assert straight.log == resumed.log
    for name, avg in straight.ema.items():
        assert _same(avg.state_dict(), resumed.ema[name].state_dict())
    for name in (MODEL_NAME, LOSS_CSV, LOSS_PNG, "info.json"):
        assert (tmp_path / name).is_file()
    assert len((tmp_path / LOSS_CSV).read_text().splitlines()) == 1 + 4


def test_cli_trains_from_folders_and_resumes(tmp_path):
    fs = default_face_set()
    for kind, meshes in (("faces", fs.vertices[:6]), ("caricatures", fs.caricatures.vertices[:6])):
        for i, v in enumerate(meshes):
            write_mesh(tmp_path / kind / f"{kind}{i}.ply", v, fs.faces)
    out = tmp_path / "model"
    args = ["train", "--out", str(out), "--faces", str(tmp_path / "faces"), "--caricatures",
            str(tmp_path / "caricatures"), "--batch-size", "2", "--threads", "1"]
    runner = CliRunner()
    result = runner.invoke(deep, args + ["--iterations", "2"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout.strip().splitlines()[-1])["iterations"] == 2
    # a second run without --resume refuses to overwrite
    again = runner.invoke(deep, args + ["--iterations", "3"])
    assert again.exit_code != 0 and "--resume" in str(again.exception)
    result = runner.invoke(deep, args + ["--iterations", "3", "--resume"])
    assert result.exit_code == 0, result.output
    info = json.loads((out / "info.json").read_text())
    assert info["iterations"] == 3 and info["n_faces"] == 6 and info["work_vertices"] == 1951
    # loss weights are configuration
    other = tmp_path / "other"
    args[args.index(str(out))] = str(other)
    result = runner.invoke(deep, args + ["--iterations", "1", "--config", "lambda_cyc=2.5",
                                         "--config", "cross_domain=false"])
    assert result.exit_code == 0, result.output
    cfg = json.loads((other / "info.json").read_text())["train_config"]
    assert cfg["lambda_cyc"] == 2.5 and cfg["cross_domain"] is False
    bad = runner.invoke(deep, args + ["--config", "lambda_nothing=1"])
    assert bad.exit_code != 0 and "lambda_nothing" in str(bad.exception)


def test_warm_start_adds_the_gain_head_and_keeps_the_source_behaviour(data, tmp_path):
    from generators.deep.networks import NetConfig

    src = Trainer(*data, seed=1, config=TrainConfig(iterations=2, batch_size=4),
                  net_config=NetConfig(input_gain=False))
    src.train(out_dir=tmp_path / "src", progress=False)
    warm = Trainer.warm_started(tmp_path / "src", *data, seed=2,
                                config=TrainConfig(iterations=3, batch_size=4, lambda_smooth=5.0))
    assert warm.net_config.input_gain and warm.iteration == 0 and warm.log == []
    assert warm.init_from["iterations"] == 2 and warm.init_from["seed"] == 1
    x = warm.data[0][:3]
    s = torch.randn(3, warm.net_config.style_dim, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.allclose(warm.ema["generator"](x, s), src.ema["generator"](x, s), atol=1e-6)
        assert torch.allclose(warm.nets.generator(x, s), src.nets.generator(x, s), atol=1e-6)
    warm.train(out_dir=tmp_path / "warm", progress=False)
    assert np.isfinite(warm.log[-1]["g_smooth"])
    info = json.loads((tmp_path / "warm" / "info.json").read_text())
    assert info["init_from"]["iterations"] == 2 and info["train_config"]["lambda_smooth"] == 5.0
    # the warm-started run resumes like any other
    again = Trainer.resume(tmp_path / "warm", *data)
    assert _same(_state(again), _state(warm)) and again.init_from == warm.init_from
    with pytest.raises(BadInput, match="no checkpoint"):
        Trainer.warm_started(tmp_path / "nowhere", *data)


def test_smoothness_term_removes_ripples_from_the_displacement(data):
    # a generator whose output layer is scaled up makes rough displacements; the
    # Laplacian term (alone, large) must make them smoother within a few steps
    trainer = Trainer(*data, seed=0, config=TrainConfig(
        iterations=15, batch_size=4, lambda_adv=0.0, lambda_sty=0.0, lambda_ds=0.0, lambda_cyc=0.0,
        lambda_rec=0.0, lambda_smooth=1.0, lambda_spread=0.0))
    with torch.no_grad():
        trainer.nets.generator.out.linear.weight.mul_(30.0)
    trainer.train(progress=False)
    first, last = trainer.log[0]["g_smooth"], trainer.log[-1]["g_smooth"]
    assert last < 0.5 * first, (first, last)


def test_cli_fine_tunes_from_another_model_folder(tmp_path):
    fs = default_face_set()
    for kind, meshes in (("faces", fs.vertices[:4]), ("caricatures", fs.caricatures.vertices[:4])):
        for i, v in enumerate(meshes):
            write_mesh(tmp_path / kind / f"{kind}{i}.ply", v, fs.faces)
    base = ["train", "--faces", str(tmp_path / "faces"), "--caricatures", str(tmp_path / "caricatures"),
            "--batch-size", "2", "--threads", "1", "--iterations", "1"]
    runner = CliRunner()
    assert runner.invoke(deep, base + ["--out", str(tmp_path / "a")]).exit_code == 0
    result = runner.invoke(deep, base + ["--out", str(tmp_path / "b"), "--init-from", str(tmp_path / "a"),
                                         "--config", "lambda_spread=2"])
    assert result.exit_code == 0, result.output
    info = json.loads((tmp_path / "b" / "info.json").read_text())
    assert info["init_from"]["iterations"] == 1 and info["train_config"]["lambda_spread"] == 2.0
    same = runner.invoke(deep, base + ["--out", str(tmp_path / "c"), "--init-from", str(tmp_path / "c")])
    assert same.exit_code != 0


def test_spread_term_measures_the_distance_gap_to_the_target_domain(data):
    trainer = Trainer(*data, seed=0, config=TrainConfig(
        iterations=10, batch_size=4, lambda_spread=1.0))
    faces, cars = trainer.data
    car, face = torch.ones(len(faces), dtype=torch.long), torch.zeros(len(cars), dtype=torch.long)
    assert trainer.spread[1] > trainer.spread[0]   # caricatures lie farther from the face mean
    # each domain matches its own spread; faces pushed outward from the face mean come nearer
    assert float(trainer._spread_loss(cars, car)) < 1e-5 and float(trainer._spread_loss(faces, face)) < 1e-5
    centre = trainer.face_centre
    gaps = [float(trainer._spread_loss(centre + k * (faces - centre), car)) for k in (1.0, 1.2, 1.4)]
    assert gaps[0] > gaps[1] > gaps[2], gaps


def _folded_over(trainer, mesh, vertex, reach):
    """``mesh`` (k, 3, normalised) with one work vertex dragged ``reach`` times the way to one of
    its neighbours, past it for ``reach > 1``: the triangles on that side turn over (a fold)."""
    faces = trainer.hierarchy.faces[0]
    neighbour = int(np.setdiff1d(faces[(faces == vertex).any(axis=1)], [vertex])[0])
    geo = mesh + trainer.work_mean      # the fold is geometric: normalised coordinates are offsets
    geo[vertex] = geo[vertex] + reach * (geo[neighbour] - geo[vertex])
    return geo - trainer.work_mean


def test_fold_term_is_zero_for_the_input_and_smooth_changes_and_positive_for_a_fold(data):
    from generators.operators import turned_over

    trainer = _trainer(data)
    x = trainer.data[0][:2]
    assert float(trainer.fold(x, x)) == 0.0
    # a rotation with a uniform scaling, and a large smooth bend (normals turn by < 45 degrees),
    # turn no triangle far
    geo = x + trainer.work_mean
    a = np.radians(30)
    rot = torch.tensor([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], dtype=x.dtype)
    assert float(trainer.fold(x, 1.3 * geo @ rot.T - trainer.work_mean)) == 0.0
    half_width = float(geo[..., 0].abs().max())
    bent = geo.clone()
    bent[..., 2] += 0.5 * geo[..., 0] ** 2 / half_width      # slope at most 1
    assert float((bent - geo).abs().max()) > 0.4 * half_width
    assert float(trainer.fold(x, bent - trainer.work_mean)) == 0.0
    vertex = int(len(trainer.work_mean) // 2)
    folded = torch.stack([_folded_over(trainer, m, vertex, 2.0) for m in x])
    faces = trainer.hierarchy.faces[0]
    flips = turned_over((x + trainer.work_mean).numpy(), (folded + trainer.work_mean).numpy(), faces).sum(axis=-1)
    assert (flips >= 2).all(), flips
    # about (1 + FOLD_COS) per flipped triangle, averaged over the triangles
    pen = float(trainer.fold(x, folded))
    assert pen >= flips.mean() / len(faces), (pen, flips)
    assert float(trainer.fold(x, torch.stack([_folded_over(trainer, m, vertex, 3.0) for m in x]))) > pen


def test_fold_term_unfolds_a_folding_generator(data):
    # a generator whose output layer is scaled up folds the work mesh; the fold
    # term alone must turn most of those triangles back within a few steps
    from generators.operators import turned_over

    trainer = Trainer(*data, seed=0, config=TrainConfig(
        iterations=15, batch_size=4, lambda_adv=0.0, lambda_sty=0.0, lambda_ds=0.0, lambda_cyc=0.0,
        lambda_rec=0.0, lambda_smooth=0.0, lambda_spread=0.0, lambda_fold=100.0))
    with torch.no_grad():
        trainer.nets.generator.out.linear.weight.mul_(30.0)

    def flips():
        x = trainer.data[0]
        with torch.no_grad():
            s = trainer.nets.mapping(torch.randn(len(x), 8, generator=torch.Generator().manual_seed(1)),
                                     torch.ones(len(x), dtype=torch.long))
            out = trainer.nets.generator(x, s)
        return turned_over((x + trainer.work_mean).numpy(), (out + trainer.work_mean).numpy(),
                           trainer.hierarchy.faces[0]).sum()

    before = flips()
    trainer.train(progress=False)
    after = flips()
    assert before > 100, before
    assert after < 0.5 * before, (before, after)
    assert trainer.log[-1]["g_fold"] < 0.5 * trainer.log[0]["g_fold"]
