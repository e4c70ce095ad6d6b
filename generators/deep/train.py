"""Training of the deep method (StarGAN v2 objectives on meshes).

One iteration = one discriminator step and one generator step on a batch whose
source and target domains are drawn at random; the target style comes
alternately from the mapping network (latent) and from a reference mesh of
the target domain (style encoder), as in StarGAN v2.

Losses (weights in :class:`TrainConfig`):

- adversarial (non-saturating logistic) with an R1 penalty on real meshes;
- style reconstruction ``|s - E_y(G(x, s))|``;
- diversity ``-|G(x, s1) - G(x, s2)|`` (weight decays linearly to 0);
- cycle ``|x - G(G(x, s), E_y(x))|`` (paper's L_cyc);
- reconstruction ``|x - G(x, E_y(x))|`` (paper's L_r);
- smoothness ``|L (G(x, s) - x)|`` with the umbrella Laplacian L of the work
  mesh, on every translated mesh (not in the paper: without it the generator
  fools the discriminator partly with small ripples);
- spread ``|mean_b r(G(x, s)) - R_y|`` per target domain y, where r is a mesh's
  RMS distance from the face domain's mean and R_y its average over domain y's
  training meshes (not in the paper: a moment-matching term; without it the
  translations stay much closer to the face domain than the caricatures lie);
- fold ``mean_t relu(c - n_t(x) . n_t(G(x, s)))`` over the work mesh's triangles t,
  on both translations (against their input x) and the cycle's back-translation
  (against the translation it undoes) (not in the paper: without it the generator creases the nose and the nasal
  bridge so hard that ~1 % of the work mesh's triangles turn over, and the
  smoothness term, an average over all vertices, hardly sees such isolated folds).

Coordinates are normalised (per-vertex mean, one global scale) before they
reach the networks; the statistics are saved with the weights.  Everything
random comes from one seeded ``torch.Generator`` whose state is checkpointed,
so a resumed run continues exactly as an uninterrupted one.
"""
from __future__ import annotations

import copy
import csv
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from caristudy_common.errors import BadInput
from generators.deep.mesh_ops import FOLD_COS, Hierarchy, cached_hierarchy, fold_penalty, uniform_laplacian
from generators.deep.networks import DOMAINS, NetConfig, Networks
from generators.deep.transfer import transfer_for

CHECKPOINT_NAME = "checkpoint.pt"
MODEL_NAME = "model.pt"
LOSS_CSV = "losses.csv"
LOSS_PNG = "losses.png"
INFO_NAME = "info.json"
FORMAT_VERSION = 1
LOSS_NAMES = ("d_real", "d_fake", "d_r1", "g_adv", "g_sty", "g_ds", "g_cyc", "g_rec", "g_smooth", "g_spread", "g_fold")
FACE, CARICATURE = DOMAINS.index("face"), DOMAINS.index("caricature")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings and loss weights (saved with the checkpoint)."""

    iterations: int = 3000
    batch_size: int = 8
    lr: float = 1e-3
    lr_mapping: float = 1e-5      # StarGAN v2: the mapping network learns 100x slower
    cross_domain: bool = True     # target = the other domain (two domains: same-domain is reconstruction)
    beta1: float = 0.0
    beta2: float = 0.99
    weight_decay: float = 1e-4
    ema_beta: float = 0.99        # moving average of G, M, E used at inference
    lambda_adv: float = 1.0
    lambda_sty: float = 1.0
    lambda_ds: float = 1.0
    lambda_cyc: float = 1.0
    lambda_rec: float = 1.0
    lambda_r1: float = 1.0
    lambda_smooth: float = 10.0   # Laplacian of the generated displacement (0 = the paper's objective)
    lambda_spread: float = 30.0   # distance-from-the-face-mean moment matching (0 = the paper's objective)
    lambda_fold: float = 300.0    # triangles turned over on the work mesh (0 = the paper's objective)
    fold_cos: float = FOLD_COS    # the fold term's threshold: cosine of the largest free normal turn
    checkpoint_every: int = 250


def set_determinism(seed: int) -> None:
    """Seed numpy and torch, and ask torch for deterministic kernels."""
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)


def normalisation(work: np.ndarray) -> tuple:
    """Per-vertex mean and one global scale (RMS deviation) of (m, k, 3) meshes."""
    mean = work.mean(axis=0)
    scale = float(np.sqrt(((work - mean) ** 2).mean()))
    return mean, max(scale, 1e-12)


def _tensor_dict(d: dict) -> dict:
    return {k: torch.as_tensor(np.ascontiguousarray(v)) for k, v in d.items()}


def _numpy_dict(d: dict) -> dict:
    return {k: v.numpy() for k, v in d.items()}


class Trainer:
    """Owns the networks, optimisers, data and random state of one training run.

    Parameters
    ----------
    faces, caricatures : (m, n, 3) float arrays, the two domains (same topology)
    faces_topology : (f, 3) int array, their triangles
    topology_key : str, the face set's topology hash
    seed : int
    config : TrainConfig
    net_config : NetConfig
    hierarchy : Hierarchy or None, default the cached one for this topology
    """

    def __init__(self, faces, caricatures, faces_topology, topology_key: str, *, seed: int = 0,
                 config: TrainConfig = TrainConfig(), net_config: NetConfig = NetConfig(), hierarchy=None):
        faces = np.asarray(faces, np.float64)
        caricatures = np.asarray(caricatures, np.float64)
        if faces.ndim != 3 or caricatures.ndim != 3 or faces.shape[1:] != caricatures.shape[1:]:
            raise BadInput(f"faces {faces.shape} and caricatures {caricatures.shape} must be "
                           "(m, n, 3) arrays of one topology")
        if len(faces) < 2 or len(caricatures) < 2:
            raise BadInput("training needs at least 2 faces and 2 caricatures")
        self.seed, self.config, self.net_config = int(seed), config, net_config
        self.topology_key = topology_key
        self.n_vertices = faces.shape[1]
        self.transfer = transfer_for(faces_topology, self.n_vertices, topology_key)
        work = [self.transfer.down(faces), self.transfer.down(caricatures)]
        self.mean, self.scale = normalisation(np.concatenate(work))
        # a checkpoint brings its own hierarchy (the cached one may have been rebuilt since)
        self.hierarchy = hierarchy if hierarchy is not None else cached_hierarchy(
            self.mean, self.transfer.work_faces, f"{topology_key}-work{self.mean.shape[0]}")
        self.data = [torch.as_tensor((w - self.mean) / self.scale, dtype=torch.float32) for w in work]
        lap_index, lap_weight = uniform_laplacian(self.hierarchy.faces[0], self.hierarchy.sizes[0])
        self.lap_index = torch.as_tensor(lap_index)
        self.lap_weight = torch.as_tensor(lap_weight, dtype=torch.float32)
        # the fold term needs geometric coordinates: x * scale + mean, up to the scale
        self.work_mean = torch.as_tensor(self.mean / self.scale, dtype=torch.float32)
        self.work_triangles = torch.as_tensor(np.asarray(self.hierarchy.faces[0], np.int64))
        self.init_from = None     # warm start: where the initial weights came from
        self.face_centre = self.data[FACE].mean(dim=0)
        self.spread = torch.stack([self._radius(d).mean() for d in self.data])   # R_y per domain
        set_determinism(self.seed)
        self.nets = Networks(self.hierarchy, net_config)
        self.ema = {name: copy.deepcopy(getattr(self.nets, name)).requires_grad_(False)
                    for name in ("generator", "mapping", "style_encoder")}
        c = config
        betas = (c.beta1, c.beta2)
        self.opt = {
            "generator": torch.optim.Adam(self.nets.generator.parameters(), c.lr, betas, weight_decay=c.weight_decay),
            "mapping": torch.optim.Adam(self.nets.mapping.parameters(), c.lr_mapping, betas, weight_decay=c.weight_decay),
            "style_encoder": torch.optim.Adam(self.nets.style_encoder.parameters(), c.lr, betas, weight_decay=c.weight_decay),
            "discriminator": torch.optim.Adam(self.nets.discriminator.parameters(), c.lr, betas, weight_decay=c.weight_decay),
        }
        self.rng = torch.Generator().manual_seed(self.seed)
        self.iteration = 0
        self.log: list = []
        self.elapsed = 0.0        # wall seconds spent in train(), summed over resumes
        self.cpu_seconds = 0.0    # process CPU seconds, likewise

    # -- one iteration ------------------------------------------------------
    def _batch(self):
        b = self.config.batch_size
        g = self.rng
        y_org = torch.randint(0, 2, (b,), generator=g)
        y_trg = torch.randint(0, 2, (b,), generator=g)
        if self.config.cross_domain:
            y_trg = 1 - y_org

        def pick(domains):
            out = torch.empty(b, *self.data[0].shape[1:])
            for d in (0, 1):
                sel = domains == d
                idx = torch.randint(0, len(self.data[d]), (int(sel.sum()),), generator=g)
                out[sel] = self.data[d][idx]
            return out

        x = pick(y_org)
        ref, ref2 = pick(y_trg), pick(y_trg)
        z = torch.randn(b, self.net_config.latent_dim, generator=g)
        z2 = torch.randn(b, self.net_config.latent_dim, generator=g)
        return x, y_org, y_trg, ref, ref2, z, z2

    def laplacian(self, d: torch.Tensor) -> torch.Tensor:
        """Umbrella Laplacian of (b, k, 3) per-vertex vectors on the work mesh."""
        idx = self.lap_index
        g = d.index_select(1, idx.reshape(-1)).reshape(d.shape[0], idx.shape[0], idx.shape[1], 3)
        return d - (g * self.lap_weight[None, :, :, None]).sum(dim=2)

    def _radius(self, m: torch.Tensor) -> torch.Tensor:
        """(b,) RMS distance of (b, k, 3) normalised meshes from the face domain's mean."""
        return (m - self.face_centre).pow(2).sum(-1).mean(-1).clamp_min(1e-12).sqrt()

    def fold(self, reference: torch.Tensor, deformed: torch.Tensor) -> torch.Tensor:
        """Mean fold penalty (:func:`mesh_ops.fold_penalty`) of normalised (b, k, 3) meshes."""
        return fold_penalty(reference + self.work_mean, deformed + self.work_mean, self.work_triangles,
                            self.config.fold_cos).mean()

    def _spread_loss(self, fake: torch.Tensor, y_trg: torch.Tensor) -> torch.Tensor:
        r = self._radius(fake)
        total = fake.new_zeros(())
        for d in (0, 1):
            sel = y_trg == d
            if bool(sel.any()):
                total = total + (r[sel].mean() - self.spread[d]).abs()
        return total

    def step(self) -> dict:
        """One discriminator and one generator update; returns the losses."""
        c, n = self.config, self.nets
        x, y_org, y_trg, ref, ref2, z, z2 = self._batch()
        latent = self.iteration % 2 == 0

        def target_styles():
            if latent:
                return n.mapping(z, y_trg), n.mapping(z2, y_trg)
            return n.style_encoder(ref, y_trg), n.style_encoder(ref2, y_trg)

        # discriminator
        x_real = x.clone().requires_grad_(True)
        out_real = n.discriminator(x_real, y_org)
        d_real = F.softplus(-out_real).mean()
        grad, = torch.autograd.grad(out_real.sum(), x_real, create_graph=True)
        d_r1 = 0.5 * grad.pow(2).flatten(1).sum(1).mean()
        with torch.no_grad():
            s_trg, _ = target_styles()
            fake = n.generator(x, s_trg)
        d_fake = F.softplus(n.discriminator(fake, y_trg)).mean()
        d_loss = d_real + d_fake + c.lambda_r1 * d_r1
        self.opt["discriminator"].zero_grad(set_to_none=True)
        d_loss.backward()
        self.opt["discriminator"].step()

        # generator, mapping network and style encoder
        s_trg, s_trg2 = target_styles()
        s_org = n.style_encoder(x, y_org)
        out = n.generator(torch.cat([x, x, x]), torch.cat([s_trg, s_trg2, s_org]))
        fake, fake2, rec = out.chunk(3)
        g_adv = F.softplus(-n.discriminator(fake, y_trg)).mean()
        g_sty = (s_trg - n.style_encoder(fake, y_trg)).abs().mean()
        g_ds = (fake - fake2).abs().mean()
        cyc = n.generator(fake, s_org)
        g_cyc = (x - cyc).abs().mean()
        g_rec = (x - rec).abs().mean()
        g_smooth = (self.laplacian(fake - x).abs().mean() + self.laplacian(fake2 - x).abs().mean()
                    + self.laplacian(cyc - fake).abs().mean()) / 3
        g_spread = (self._spread_loss(fake, y_trg) + self._spread_loss(fake2, y_trg)) / 2
        g_fold = (self.fold(x, fake) + self.fold(x, fake2) + self.fold(fake, cyc)) / 3 \
            if c.lambda_fold else fake.new_zeros(())
        lambda_ds = c.lambda_ds * max(0.0, 1.0 - self.iteration / max(c.iterations, 1))
        g_loss = (c.lambda_adv * g_adv + c.lambda_sty * g_sty - lambda_ds * g_ds
                  + c.lambda_cyc * g_cyc + c.lambda_rec * g_rec + c.lambda_smooth * g_smooth
                  + c.lambda_spread * g_spread + c.lambda_fold * g_fold)
        for name in ("generator", "mapping", "style_encoder"):
            self.opt[name].zero_grad(set_to_none=True)
        self.opt["discriminator"].zero_grad(set_to_none=True)
        g_loss.backward()
        for name in ("generator", "mapping", "style_encoder"):
            self.opt[name].step()
        self._update_ema()
        self.iteration += 1
        losses = dict(zip(LOSS_NAMES, (float(v.detach()) for v in (d_real, d_fake, d_r1, g_adv, g_sty, g_ds, g_cyc, g_rec, g_smooth, g_spread, g_fold))))
        self.log.append({"iteration": self.iteration, **losses})
        return losses

    @torch.no_grad()
    def _update_ema(self):
        beta = self.config.ema_beta
        for name, avg in self.ema.items():
            for p_avg, p in zip(avg.parameters(), getattr(self.nets, name).parameters()):
                p_avg.lerp_(p, 1.0 - beta)

    def train(self, iterations: int | None = None, out_dir=None, progress: bool = True) -> None:
        """Run up to ``iterations`` (total, default the config's), checkpointing into ``out_dir``."""
        total = self.config.iterations if iterations is None else int(iterations)
        start, cpu_start = time.perf_counter(), time.process_time()
        elapsed0, cpu0 = self.elapsed, self.cpu_seconds
        with tqdm(total=total, initial=self.iteration, desc="deep train", unit="it",
                  disable=not progress) as bar:
            while self.iteration < total:
                losses = self.step()
                self.elapsed = elapsed0 + time.perf_counter() - start
                self.cpu_seconds = cpu0 + time.process_time() - cpu_start
                bar.update(1)
                if self.iteration % 10 == 0:
                    bar.set_postfix(adv=f"{losses['g_adv']:.2f}", cyc=f"{losses['g_cyc']:.3f}",
                                    d=f"{losses['d_real'] + losses['d_fake']:.2f}")
                if out_dir is not None and self.iteration % self.config.checkpoint_every == 0:
                    self.save_checkpoint(out_dir)
                    self.save_model(out_dir)  # a usable model at every checkpoint
        if out_dir is not None:
            self.save_checkpoint(out_dir)
            self.save_model(out_dir)

    # -- persistence -----------------------------------------------------------
    def _common(self) -> dict:
        return {
            "format_version": FORMAT_VERSION,
            "seed": self.seed,
            "net_config": self.net_config.as_dict(),
            "train_config": asdict(self.config),
            "topology_key": self.topology_key,
            "n_vertices": self.n_vertices,
            "mean": torch.as_tensor(self.mean),
            "scale": self.scale,
            "hierarchy": _tensor_dict(self.hierarchy.to_arrays()),
            "transfer": _tensor_dict(self.transfer.to_arrays()),
            "init_from": json.dumps(self.init_from),
        }

    def save_checkpoint(self, out_dir) -> Path:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        state = self._common()
        state.update(
            iteration=self.iteration, elapsed=self.elapsed, cpu_seconds=self.cpu_seconds,
            nets=self.nets.state_dict(),
            ema={k: v.state_dict() for k, v in self.ema.items()},
            opt={k: v.state_dict() for k, v in self.opt.items()},
            rng=self.rng.get_state(), torch_rng=torch.get_rng_state(),
            log=[[row[k] for k in ("iteration",) + LOSS_NAMES] for row in self.log])
        path = out / CHECKPOINT_NAME
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(path)
        self.write_log(out)
        return path

    @classmethod
    def resume(cls, out_dir, faces, caricatures, faces_topology, topology_key: str,
               iterations: int | None = None) -> "Trainer":
        """Rebuild a trainer from ``out_dir``'s last checkpoint."""
        path = Path(out_dir) / CHECKPOINT_NAME
        if not path.is_file():
            raise BadInput(f"{path}: no checkpoint to resume from")
        state = torch.load(path, weights_only=True)
        if state.get("format_version") != FORMAT_VERSION:
            raise BadInput(f"{path}: checkpoint format {state.get('format_version')} is not {FORMAT_VERSION}")
        if state["topology_key"] != topology_key:
            raise BadInput(f"{path}: checkpoint was trained on topology {state['topology_key']}, "
                           f"these faces have {topology_key}")
        # checkpoints written before the fold term trained without it (and before fold_cos, at 0.25)
        config = TrainConfig(**{"lambda_fold": 0.0, "fold_cos": 0.25, **state["train_config"]})
        if iterations is not None:
            config = replace(config, iterations=int(iterations))
        self = cls(faces, caricatures, faces_topology, topology_key, seed=state["seed"],
                   config=config, net_config=NetConfig.from_dict(state["net_config"]),
                   hierarchy=Hierarchy.from_arrays(_numpy_dict(state["hierarchy"])))
        self.nets.load_state_dict(state["nets"])
        for k, v in self.ema.items():
            v.load_state_dict(state["ema"][k])
        for k, v in self.opt.items():
            v.load_state_dict(state["opt"][k])
        self.rng.set_state(state["rng"])
        torch.set_rng_state(state["torch_rng"])
        self.iteration = int(state["iteration"])
        self.elapsed = float(state["elapsed"])
        self.cpu_seconds = float(state["cpu_seconds"])
        # checkpoints older than a loss column have NaN there
        self.log = [{**dict.fromkeys(LOSS_NAMES, float("nan")), **dict(zip(("iteration",) + LOSS_NAMES, row))}
                    for row in state["log"]]
        self.init_from = json.loads(state.get("init_from", "null"))
        return self

    @classmethod
    def warm_started(cls, source_dir, faces, caricatures, faces_topology, topology_key: str, *, seed: int = 0,
                     config: TrainConfig = TrainConfig(), net_config: NetConfig = NetConfig()) -> "Trainer":
        """A new run that starts from the weights of another run's checkpoint (fine-tuning).

        Networks, moving averages and mesh hierarchy come from the source;
        parameters the source lacks (the generator's gain head, added later)
        start at gain 0, i.e. the source's behaviour.  Optimisers, random state,
        iteration counter and log start afresh, under this run's config and seed.
        """
        path = Path(source_dir) / CHECKPOINT_NAME
        if not path.is_file():
            raise BadInput(f"{path}: no checkpoint to start from")
        state = torch.load(path, weights_only=True)
        if state.get("format_version") != FORMAT_VERSION or state["topology_key"] != topology_key:
            raise BadInput(f"{path}: not a format-{FORMAT_VERSION} checkpoint of topology {topology_key}")
        self = cls(faces, caricatures, faces_topology, topology_key, seed=seed, config=config,
                   net_config=net_config, hierarchy=Hierarchy.from_arrays(_numpy_dict(state["hierarchy"])))
        if not np.allclose(state["mean"].numpy(), self.mean) or not np.isclose(state["scale"], self.scale):
            raise BadInput(f"{path}: was trained on other data (normalisation differs)")
        src_cfg = NetConfig.from_dict(state["net_config"])
        if replace(src_cfg, input_gain=self.net_config.input_gain) != self.net_config:
            raise BadInput(f"{path}: network sizes {src_cfg} differ from {self.net_config}")

        def load(module, sd, prefix=""):
            missing, unexpected = module.load_state_dict(sd, strict=False)
            extra = [k for k in missing if not k.startswith(prefix + "gain.")]
            if extra or unexpected:
                raise BadInput(f"{path}: weights do not fit ({extra + unexpected})")

        load(self.nets, state["nets"], "generator.")
        for k, v in self.ema.items():
            load(v, state["ema"][k])
        if self.net_config.input_gain and not src_cfg.input_gain:
            for g in (self.nets.generator, self.ema["generator"]):  # start at gain 0 (source behaviour)
                with torch.no_grad():
                    g.gain.linear.weight.zero_()
                    g.gain.linear.bias.zero_()
        prior = json.loads(state.get("init_from", "null"))
        self.init_from = {"checkpoint": str(path), "iterations": int(state["iteration"]),
                          "seed": int(state["seed"]), "train_config": state["train_config"], "init_from": prior}
        return self

    @torch.no_grad()
    def style_bank(self, domain: int) -> torch.Tensor:
        """Style codes (EMA encoder) of every training mesh of ``domain``."""
        enc = self.ema["style_encoder"]
        data = self.data[domain]
        return torch.cat([enc(data[i:i + 256], torch.full((len(data[i:i + 256]),), domain, dtype=torch.long))
                          for i in range(0, len(data), 256)])

    def save_model(self, out_dir) -> Path:
        """The inference model: EMA generator, mapping network, style encoder, statistics."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        state = self._common()
        state.update(iteration=self.iteration, elapsed=self.elapsed,
                     weights={k: v.state_dict() for k, v in self.ema.items()},
                     ops=self.nets.ops.state_dict(),
                     style_bank=[self.style_bank(FACE), self.style_bank(CARICATURE)])
        path = out / MODEL_NAME
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(path)
        info = {"iterations": self.iteration, "seed": self.seed, "training_seconds": round(self.elapsed, 1),
                "training_cpu_seconds": round(self.cpu_seconds, 1),
                "n_faces": len(self.data[FACE]), "n_caricatures": len(self.data[CARICATURE]),
                "n_vertices": self.n_vertices, "work_vertices": int(self.mean.shape[0]),
                "hierarchy": list(self.hierarchy.sizes), "topology_key": self.topology_key,
                "torch": torch.__version__, "threads": torch.get_num_threads(),
                "train_config": asdict(self.config), "net_config": self.net_config.as_dict(),
                "init_from": self.init_from}
        (out / INFO_NAME).write_text(json.dumps(info, indent=2) + "\n")
        return path

    def write_log(self, out_dir) -> None:
        """Loss log as CSV and as a PNG plot (moving averages)."""
        out = Path(out_dir)
        with open(out / LOSS_CSV, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(("iteration",) + LOSS_NAMES)
            for row in self.log:
                w.writerow([row["iteration"]] + [f"{row[k]:.6g}" for k in LOSS_NAMES])
        plot_losses(self.log, out / LOSS_PNG)


def plot_losses(log: list, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not log:
        return
    it = np.array([r["iteration"] for r in log])
    window = max(1, min(50, len(log) // 20))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, names, title in ((axes[0], ("d_real", "d_fake", "g_adv", "d_r1"), "adversarial"),
                             (axes[1], ("g_cyc", "g_rec", "g_sty", "g_ds", "g_smooth", "g_spread", "g_fold"), "cycle / reconstruction / style")):
        for name in names:
            v = np.array([r[name] for r in log])
            smooth = np.convolve(v, np.ones(window) / window, mode="valid")
            ax.plot(it[window - 1:], smooth, label=name)
        ax.set_xlabel("iteration")
        ax.set_title(title)
        ax.legend()
        ax.grid(alpha=0.3)
    axes[1].set_yscale("log")
    fig.suptitle(f"deep training losses (moving average over {window} iterations)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
