"""The small ``lab`` weights the project trains itself and ships, and the functions that reproduce them.

Layout (``creste_lab/weights/lab/``, installed with the package):

- ``encoder/`` — an encoder export (:func:`creste_lab.encoder.export.export_encoder`): ``contract.json``
  and ``model.safetensors`` stored in float16 (:func:`pack_export`; loading casts back to float32);
- ``reward/`` — the MS-FCN trained by counterfactual IRL (Phases I–III) on that encoder's ``y_bev``;
- ``reward_nocf/`` — the same reward after Phase I only (no counterfactuals);
- ``reward_gt/``, ``reward_gt_nocf/`` — the MS-FCN after Phase III and after Phase I, trained on the
  *ground-truth* structured BEV of the training areas (the closed-loop benchmark's learned rows,
  ``creste-lab evaluate``);
- ``provenance.json`` — the commands and the data that produced them, and their held-out metrics.

:func:`train_runtime_reward` is the reward half of the recipe: expert windows of generated sequences
whose inputs are the *encoder's* structured BEV of each window's first frame (what the robot perceives,
not the ground truth), then the active-learning loop with the simulated operator.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save

from creste_lab.data.atomic import atomic_save_json, atomic_write_bytes
from creste_lab.encoder.export import load_safetensors
from creste_lab.runtime.pipeline import CrestePipeline

__all__ = ["WEIGHTS_ROOT", "lab_weights", "pack_export", "encoder_window_features", "train_runtime_reward", "score_rewards"]

log = logging.getLogger(__name__)

WEIGHTS_ROOT = Path(__file__).resolve().parents[1] / "weights"
"""Where shipped weights live inside the package."""


def lab_weights(part: str = "encoder") -> Path:
    """Folder of a shipped ``lab`` part: ``"encoder"``, ``"reward"``, ``"reward_nocf"``, ``"reward_gt"`` or ``"reward_gt_nocf"``.

    Raises:
        FileNotFoundError: the part is not shipped in this install (with the command that makes it).
    """
    parts = ("encoder", "reward", "reward_nocf", "reward_gt", "reward_gt_nocf")
    if part not in parts:
        raise ValueError(f"lab_weights: part must be one of {parts}, got {part!r}")
    p = WEIGHTS_ROOT / "lab" / part
    marker = p / ("contract.json" if part == "encoder" else "reward.json")
    if not marker.is_file():
        raise FileNotFoundError(f"no shipped lab {part} weights at {p}; make them with `creste-lab train-runtime-weights` "
                                "(see creste_lab/runtime/weights.py)")  # fmt: skip
    return p


def pack_export(src: str | Path, dst: str | Path, *, dtype: torch.dtype = torch.float16) -> Path:
    """Copy an encoder export with its floating-point tensors stored as ``dtype`` (half the size for fp16).

    ``load_exported`` reads either: ``load_state_dict`` casts into the float32 parameters.
    """
    src, dst = Path(src), Path(dst)
    sd = load_safetensors(src / "model.safetensors")
    packed = {k: (v.to(dtype) if v.is_floating_point() else v).contiguous() for k, v in sd.items()}
    dst.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(dst / "model.safetensors", save(packed))
    shutil.copyfile(src / "contract.json", dst / "contract.json")
    return dst


def encoder_window_features(pipeline, root: str | Path, sequence: str):
    """``window → (C, H, W)`` reward input from the runtime's encoder on the window's first frame."""
    from creste_lab.data.coda import CodaDataset
    from creste_lab.reward.bev_inputs import reward_input_from_bev

    ds = CodaDataset(root)

    def features(window) -> torch.Tensor:
        frame = ds.frame(sequence, int(window.frame))
        y = pipeline.perceive(*pipeline.preprocess(frame))
        return reward_input_from_bev(y, pipeline.spec)[0].cpu()

    return features


def train_runtime_reward(encoder_dir: str | Path, sequences: Sequence[tuple[str | Path, str]], out_dir: str | Path, *,
                         preset: str = "lab", every: int = 2, seed: int = 0, quick: bool | None = None, rounds: int | None = None,
                         heldout: Sequence[tuple[str | Path, str]] = (), progress: bool = True) -> dict:  # fmt: skip
    """Train the runtime's reward on the encoder's output: Phase I (→ ``reward_nocf/``) and Phases II–III (→ ``reward/``).

    Args:
        encoder_dir: an encoder export (the one the runtime will run).
        sequences: ``(root, sequence)`` generated sequences (with ``sim_gt``) to train on.
        out_dir: writes ``reward/``, ``reward_nocf/``, ``annotations/`` and ``report.json``.
        preset: reward preset.
        every: a window starts at every ``every``-th frame.
        seed: seed of initialisation, shuffling and counterfactual sampling.
        quick: the preset's quick settings (default: follow ``CRESTE_LAB_FAST``).
        rounds: Phase II–III rounds (default: the preset's).
        heldout: ``(root, sequence)`` pairs scored after training (expert match, ranking accuracy, regret).
        progress: tqdm bars.

    Returns:
        The report (also written to ``report.json``).
    """
    from creste_lab.reward.active import run_active_learning
    from creste_lab.reward.annotations import AnnotationStore
    from creste_lab.reward.config import get_reward_preset
    from creste_lab.reward.train import save_checkpoint

    out = Path(out_dir)
    pipe = CrestePipeline.from_exports(encoder_dir, None)  # perception only
    cfg = get_reward_preset(preset, quick=quick)
    if rounds is not None:
        cfg = dataclasses.replace(cfg, active=dataclasses.replace(cfg.active, rounds=rounds))
    demos, worlds = _encoder_demos(pipe, sequences, preset, every)
    log.info("runtime reward: %d windows, %d input channels", len(demos), demos.features.shape[1])
    store = AnnotationStore(out / "annotations")
    res = run_active_learning(demos, cfg, store, generator=torch.Generator().manual_seed(seed), rng=np.random.default_rng(seed),
                              out_dir=out / "phases", world_of=worlds.__getitem__, progress=progress)  # fmt: skip
    enc_rec = json.loads((Path(encoder_dir) / "contract.json").read_text())
    extra = {"input": "encoder y_bev", "encoder_outputs": enc_rec["contract"]["outputs"]["y_bev"], "preset": preset,
             "sequences": [f"{r}:{s}" for r, s in sequences]}  # fmt: skip
    final = res.rounds[-1].train.model if res.rounds else res.phase1.model
    save_checkpoint(res.phase1.model, out / "reward_nocf", extra={**extra, "phase": "I (no counterfactuals)"})
    save_checkpoint(final, out / "reward", extra={**extra, "phase": "III (counterfactuals)"})
    report: dict = {"windows": len(demos), "bad_counterfactuals": res.rounds[-1].num_bad if res.rounds else 0}
    if heldout:
        report.update(score_rewards(encoder_dir, {"nocf": out / "reward_nocf", "cf": out / "reward"}, heldout,
                                    out / "heldout_annotations", preset=preset, every=every, seed=seed))  # fmt: skip
    atomic_save_json(out / "report.json", report)
    return report


def _encoder_demos(pipe, pairs, preset: str, every: int):
    """Windows of ``(root, sequence)`` pairs with encoder features; windows keyed to their sequence's world crop."""
    from creste_lab.reward.demos import concat_demo_sets, sequence_demo_set
    from creste_lab.sim.groundtruth import load_ground_truth

    worlds: dict[str, object] = {}
    sets = []
    for root, seq in pairs:
        key = f"{Path(root).name}:{seq}"
        worlds[key] = load_ground_truth(root, seq).world
        d = sequence_demo_set(root, seq, preset=preset, every=every, features=encoder_window_features(pipe, root, seq))
        sets.append(dataclasses.replace(d, windows=tuple(dataclasses.replace(w, area=key) for w in d.windows)))
    return concat_demo_sets(sets), worlds


def score_rewards(encoder_dir: str | Path, rewards: dict[str, str | Path], pairs: Sequence[tuple[str | Path, str]],
                  store_dir: str | Path, *, preset: str = "lab", every: int = 2, seed: int = 0) -> dict:  # fmt: skip
    """Held-out metrics of reward checkpoints on the encoder's output, with counterfactuals to rank.

    Every held-out window gets counterfactual candidates labelled by the simulated operator (stored in
    ``store_dir``, never trained on), so the report has the ranking accuracy besides expert match and regret.

    Returns:
        ``{f"heldout_{name}": metrics}``.
    """
    from creste_lab.reward.active import annotate_windows
    from creste_lab.reward.annotations import AnnotationStore
    from creste_lab.reward.config import get_reward_preset
    from creste_lab.reward.evaluate import evaluate_reward
    from creste_lab.reward.train import load_checkpoint, predict_reward

    cfg = get_reward_preset(preset)
    test, worlds = _encoder_demos(CrestePipeline.from_exports(encoder_dir, None), pairs, preset, every)
    store = AnnotationStore(store_dir)
    annotate_windows(test, np.arange(len(test)), cfg, store, np.random.default_rng([seed, 99]), world_of=worlds.__getitem__)
    anns = store.load_many([test.key(k) for k in range(len(test))])
    ann_list = [anns.get(test.key(k)) for k in range(len(test))]
    out = {}
    for name, path in rewards.items():
        m = evaluate_reward(predict_reward(load_checkpoint(Path(path)), test.features), test, cfg.irl, worlds.__getitem__, annotations=ann_list)
        out[f"heldout_{name}"] = {k: (float(v) if np.isfinite(v) else None) for k, v in dataclasses.asdict(m).items()}
    return out
