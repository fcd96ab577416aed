"""Plot latency and peak memory vs history length from ``bench_latency.json`` files.

    python scripts/plot_bench.py --inputs docs/bench/bench_latency_h100_b1.json --out docs/media/latency_vs_history.png

TempoFit (history = capacity C) and frame stacking (history = k frames) at B=1, with the
memoryless policy as the history-1 baseline of both curves.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import tyro


@dataclasses.dataclass
class Args:
    inputs: tuple[Path, ...]
    """bench_latency.json files (rows are merged; later files win)."""
    out: Path = Path("docs/media/latency_vs_history.png")


def main(args: Args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, device = {}, None
    for p in args.inputs:
        d = json.loads(Path(p).read_text())
        device = d.get("environment", {}).get("device", device)
        for r in d["rows"]:
            if "error" not in r:
                rows[r["row"]] = r
    b1 = [r for r in rows.values() if r["batch"] == 1]
    base = next((r for r in b1 if r["kind"] == "memoryless"), None)
    if base is None:
        raise SystemExit("plot_bench: no memoryless B=1 row in the inputs")
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for kind, style in (("tempofit", "o-"), ("framestack", "s--")):
        pts = sorted([(1, base)] + [(r["history"], r) for r in b1 if r["kind"] == kind], key=lambda t: t[0])
        label = {"tempofit": "TempoFit (C frames of K/V)", "framestack": "frame stacking (k frames)"}[kind]
        ax1.plot([h for h, _ in pts], [r["median_ms"] for _, r in pts], style, label=label)
        ax2.plot([h for h, _ in pts], [r["peak_bytes"] / 2**20 for _, r in pts], style, label=label)
    for ax, ylabel in ((ax1, "policy_step median latency (ms)"), (ax2, "peak GPU memory (MiB)")):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("history length (frames)")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.suptitle(f"π0.5 (pi05_libero dims, bf16), B=1, {device}")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main(tyro.cli(Args))
