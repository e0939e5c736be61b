"""Worker of the 2-process test: ``torchrun --nproc_per_node=2 ddp_worker.py OUT`` (gloo, CPU)."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
import torch.distributed as dist

sys.path.insert(0, str(Path(__file__).parent))
from conftest import SyntheticLabels, tiny_encoder_config, tiny_pipeline  # noqa: E402
from creste_lab.encoder.model import CresteEncoder  # noqa: E402
from creste_lab.encoder.train import train_stage  # noqa: E402


def main() -> None:
    out = Path(sys.argv[1])
    dist.init_process_group("gloo")
    rank = dist.get_rank()
    torch.manual_seed(100 + rank)  # different initial weights per rank: rank 0's must win
    m = CresteEncoder(tiny_encoder_config(freeze_epochs=0), tiny_pipeline())
    init = {k: v.clone() for k, v in m.state_dict().items()}
    dist.barrier()
    train_stage(m, SyntheticLabels(n=8), out / "run", stage=2, epochs=1, max_steps=2, progress=False)
    state = {k: v.clone() for k, v in m.state_dict().items()}
    changed = any(not torch.equal(init[k], v) for k, v in state.items() if v.is_floating_point())
    torch.save({"state": state, "steps": 2, "changed": changed}, out / f"rank{rank}.pt")
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
