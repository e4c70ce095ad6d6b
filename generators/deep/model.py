"""A trained deep model: loading and inference (no training code needed).

The committed model for the built-in face set lives in this package's
``model/`` folder and is used when no ``model_dir`` is given.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from caristudy_common.errors import BadInput
from generators.deep.mesh_ops import Hierarchy
from generators.deep.networks import DOMAINS, NetConfig, Networks
from generators.deep.train import FORMAT_VERSION, MODEL_NAME, _numpy_dict
from generators.deep.transfer import Transfer

DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "model"
STYLE_SOURCES = ("dataset", "latent")
INFERENCE_THREADS = 1   # the networks are small: more threads only contend (measured 8 vs ~200 ms
                        # per face on 2 busy cores)


@contextmanager
def _threads(n: int):
    before = torch.get_num_threads()
    if before != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if before != n:
            torch.set_num_threads(before)


def rigid_fit(points: np.ndarray, reference: np.ndarray) -> tuple:
    """Rotation R and translation t with ``points @ R.T + t`` closest to reference (Kabsch)."""
    from generators.alignment import fit_rigid

    tr = fit_rigid(points, reference)
    return tr.rotation, tr.target_centre - tr.source_centre @ tr.rotation.T


@dataclass(eq=False)
class DeepModel:
    """Inference networks (moving averages) with their statistics.

    Attributes
    ----------
    nets : Networks (generator, mapping, style_encoder used; eval mode)
    mean : (k, 3) float64, per-vertex mean of the training meshes on the work mesh (metres)
    scale : float, global normalisation scale (metres)
    transfer : Transfer, fine mesh <-> work mesh
    topology_key : str; n_vertices : int
    style_bank : dict domain -> (m, style_dim) tensor, style codes of the training meshes
    info : dict, iterations, seed, training time
    """

    nets: Networks
    mean: np.ndarray
    scale: float
    transfer: Transfer
    topology_key: str
    n_vertices: int
    style_bank: dict
    info: dict
    path: Path

    def __post_init__(self):
        self.mean_fine = self.transfer.up(self.mean)
        self._smoothers = {}

    def smooth(self, displacement: np.ndarray, amount: float) -> np.ndarray:
        """Implicit graph-Laplacian smoothing ``(I + amount L) d' = d`` on the work mesh.

        Removes the network's small bumps (a few edges long) and keeps the
        large-scale deformation; factorized once per amount.
        """
        if amount <= 0:
            return displacement
        key = float(amount)
        if key not in self._smoothers:
            import scipy.sparse as sp
            from scipy.sparse.linalg import splu

            f = self.transfer.work_faces
            k = len(self.mean)
            e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
            adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(k, k)).tocsr()
            adj = ((adj + adj.T) > 0).astype(float)
            lap = sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
            self._smoothers[key] = splu(sp.csc_matrix(sp.identity(k) + key * lap))
        return self._smoothers[key].solve(np.asarray(displacement, np.float64))

    # -- preparation ------------------------------------------------------------
    def _to_network(self, vertices: np.ndarray):
        """Fine vertices -> (normalised work tensor, work vertices, rigid transform)."""
        rot, t = rigid_fit(vertices, self.mean_fine)
        aligned = vertices @ rot.T + t
        work = self.transfer.down(aligned)
        x = torch.as_tensor((work - self.mean) / self.scale, dtype=torch.float32)[None]
        return x, aligned, (rot, t)

    @torch.no_grad()
    def style_of(self, reference: np.ndarray, domain: str = "caricature") -> torch.Tensor:
        """(1, style_dim) style code of a reference mesh (fine vertices) for ``domain``."""
        x, _, _ = self._to_network(np.asarray(reference, np.float64))
        with _threads(INFERENCE_THREADS):
            return self.nets.style_encoder(x, torch.tensor([DOMAINS.index(domain)]))

    @torch.no_grad()
    def sample_style(self, seed: int, domain: str = "caricature", source: str = "dataset") -> torch.Tensor:
        """(1, style_dim) style: a random training mesh's code, or the mapping of a random latent."""
        d = DOMAINS.index(domain)
        g = torch.Generator().manual_seed(int(seed))
        if source == "dataset":
            bank = self.style_bank[domain]
            return bank[int(torch.randint(0, len(bank), (1,), generator=g))][None]
        if source == "latent":
            z = torch.randn(1, self.nets.cfg.latent_dim, generator=g)
            with _threads(INFERENCE_THREADS):
                return self.nets.mapping(z, torch.tensor([d]))
        raise BadInput(f"deep: style source {source!r} must be one of {list(STYLE_SOURCES)}")

    @torch.no_grad()
    def translate(self, vertices: np.ndarray, style: torch.Tensor, strength: float = 1.0,
                  smoothing: float = 0.0) -> np.ndarray:
        """Apply the generator with ``style``; returns fine vertices (n, 3) in the input's frame.

        The network's displacement on the work mesh goes up to the fine mesh
        through the transfer (Loop subdivision on the built-in topology) and is
        scaled by ``strength`` (0 = input, 1 = network output), after an
        optional :meth:`smooth` of the displacement.
        """
        v = np.asarray(vertices, np.float64)
        x, aligned, (rot, t) = self._to_network(v)
        with _threads(INFERENCE_THREADS):
            out = self.nets.generator(x, style)
        disp_work = self.smooth((out - x)[0].double().numpy() * self.scale, smoothing)
        result = aligned + strength * self.transfer.up(disp_work)
        return (result - t) @ rot  # undo the alignment (rot is orthogonal)


def load_model(model_dir=None) -> DeepModel:
    """Load ``model_dir`` (default: the committed model), cached per file version."""
    folder = Path(model_dir) if model_dir is not None else DEFAULT_MODEL_DIR
    path = folder / MODEL_NAME
    if not path.is_file():
        raise BadInput(f"deep: no trained model in {folder} (expected {MODEL_NAME}; "
                       "train one with `caristudy deep train --out DIR`)")
    stat = path.stat()
    return _load(str(path.resolve()), stat.st_mtime_ns, stat.st_size)


@lru_cache(maxsize=4)
def _load(path: str, mtime_ns: int, size: int) -> DeepModel:
    import pickle

    try:
        state = torch.load(path, weights_only=True)
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as exc:
        raise BadInput(f"deep: {path} is not a readable model ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format_version") != FORMAT_VERSION:
        raise BadInput(f"deep: {path} is not a model of format {FORMAT_VERSION}")
    hierarchy = Hierarchy.from_arrays(_numpy_dict(state["hierarchy"]))
    nets = Networks(hierarchy, NetConfig.from_dict(state["net_config"]))
    for name, sd in state["weights"].items():
        getattr(nets, name).load_state_dict(sd)
    nets.eval().requires_grad_(False)
    transfer = Transfer.from_arrays(_numpy_dict(state["transfer"]))
    bank = {DOMAINS[i]: b for i, b in enumerate(state["style_bank"])}
    info = {"iterations": int(state["iteration"]), "seed": int(state["seed"]),
            "training_seconds": float(state["elapsed"])}
    return DeepModel(nets=nets, mean=state["mean"].double().numpy(), scale=float(state["scale"]),
                     transfer=transfer, topology_key=state["topology_key"],
                     n_vertices=int(state["n_vertices"]), style_bank=bank, info=info, path=Path(path))
