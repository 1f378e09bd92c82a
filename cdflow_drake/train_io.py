"""What training reads and writes besides the network: dataset splits and zero-set pools as tensors, model cards.

Shared by ``train`` (which also re-exports these) and ``evaluate``, so neither imports the other's module back.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .models import CDFlowBatch


def load_batch(data_dir: Path, split: str) -> CDFlowBatch:
    """A dataset split (``cdflow_drake.sampling`` shards) as one float32 ``CDFlowBatch``."""
    from .sampling.dataset import load_split

    d = load_split(data_dir, split)
    if not d:
        raise FileNotFoundError(f"{data_dir} has no {split!r} shards; run `python -m cdflow_drake.sampling`")
    t = {k: torch.as_tensor(v) for k, v in d.items() if k in ("q", "p", "y_d", "y_g", "qp", "mask")}
    keep = torch.isfinite(t["y_d"]) & torch.isfinite(t["y_g"]).all(1) & t["mask"].any(1)
    return CDFlowBatch(t["q"][keep].float(), t["p"][keep].float(), t["y_d"][keep].float(), t["y_g"][keep].float(),
                       t["qp"][keep].float(), t["mask"][keep].bool())


def load_pool_tensors(data_dir: Path, split: str) -> dict[str, torch.Tensor]:
    """A zero-set pool split (``sampling.pool``) as float32 / bool / long tensors."""
    from .sampling.pool import load_pool

    d = load_pool(data_dir, split)
    out = {}
    for k, v in d.items():
        t = torch.as_tensor(v)
        out[k] = t.float() if t.is_floating_point() else (t.long() if k == "group" else t)
    return out


def model_card_markdown(card: dict) -> str:
    """A human-readable model card."""
    m = card.get("heldout_metrics") or {}
    lines = [
        f"# Model card: `{card['field']}`",
        "",
        f"- Command: `{card.get('command')}` (seed {card['seed']}, preset `{card['preset']}`)",
        f"- Parameters: {card['n_parameters']:,}; architecture: `{card['model_config']}`",
        f"- Training wall time: {card['train_wall_s'] / 60:.1f} min on {card['train_threads']} CPU threads, torch {card['torch']}",
        f"- Data: `{card['data_dir']}`, manifest {json.dumps(card['data_manifest'], default=str)[:600]}",
        *[f"- Also trained on `{d}` ({m.get('sizes', {}).get('train')} pairs"
          + (f"; contacts drawn from the configuration bank `{m['bank']['path']}`: {m['bank']['configurations']} "
             f"configurations, sha256 `{m['bank']['sha256'][:12]}`" if m.get("bank") else "")
          + f"), manifest {json.dumps(m, default=str)[:400]}" for d, m in (card.get("extra_data_manifests") or {}).items()],
        f"- Robot geometry hash: `{card['geometry_hash']}` (checked when loading)",
        *([f"- Zero level: {card['zero_level']:+.4f} rad (a low quantile of the head's held-out error on the zero "
           f"set, `SceneField.zero_level`; the button task projects onto it)"
           + (f", written by `{card['zero_level_command']}`" if card.get("zero_level_command") else "")]
          if card.get("zero_level") else []),
        *([f"- Group offsets (rad, subtracted from each link group's value when loaded; a high quantile of the "
           f"group's held-out over-estimate near contact): {', '.join(f'{v:.4f}' for v in card['group_offsets'])}"
           + (f", written by `{card['group_offsets_command']}`" if card.get("group_offsets_command") else "")]
          if card.get("group_offsets") else []),
        "",
        "## Held-out metrics",
        "",
        "| metric | value |",
        "| --- | --- |",
        *[f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in m.items()
          if not isinstance(v, dict)],
        "",
    ]
    bands = {k: v for k, v in m.items() if isinstance(v, dict)}
    if bands:
        lines += ["Per distance band of the exact held-out labels (rad; MAE, bias = mean(pred - label), sign agreement):",
                  "", "| band | n | MAE | bias | sign |", "| --- | --- | --- | --- | --- |",
                  *[f"| {k.removeprefix('band')} | {v['n']} | {v['mae']:.4f} | {v['bias']:+.4f} | {v['sign']:.3f} |"
                    for k, v in bands.items()], ""]
    return "\n".join(lines)
