"""Plot solves/s vs batch size (kdto on each device, IPOPT serial and one process per core)
from benchmarks/results/bench_batch.json into benchmarks/figures/solves_per_s.png.

    .venv/bin/python benchmarks/plot_results.py [--segments 50] [--inner ipm]

Each kdto series is one device / dtype / mesh size; dotted: converged solves only (a member
that stopped unconverged counts for nothing), with "k/B conv." at each point.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", default=str(HERE / "results" / "bench_batch.json"))
    ap.add_argument("--segments", type=int, default=None, help="default: every mesh size")
    ap.add_argument("--inner", default="ipm")
    ap.add_argument("--out", default=str(HERE / "figures" / "solves_per_s.png"))
    a = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [
        r
        for r in json.loads(Path(a.json).read_text())
        if (a.segments is None or r.get("segments") == a.segments) and r.get("inner") == a.inner
    ]
    if not rows:
        raise SystemExit(f"no rows with {a.segments} segments and inner={a.inner} in {a.json}")
    series = defaultdict(list)
    ipopt = defaultdict(list)
    for r in rows:
        short = r["device"].split(" (")[0].upper()
        name = r["device"].split("(", 1)[-1].rstrip(")")
        mode = ", lax.map" if r.get("batch_mode") == "map" else ""
        label = f"kdto {short} {r['dtype']} N={r['segments']}{mode} ({name})"
        series[(label, r["device"])].append(r)
        if r.get("ipopt_solves_per_s"):
            ipopt[(r["device"], r["segments"])].append(r)

    fig, ax = plt.subplots(figsize=(7.5, 5))
    markers = iter("osD^v<>p*")
    for (label, _dev), rs in sorted(series.items()):
        rs = sorted(rs, key=lambda r: r["batch"])
        b = [r["batch"] for r in rs]
        ax.plot(b, [r["solves_per_s"] for r in rs], marker=next(markers), label=label)
        color = ax.lines[-1].get_color()
        conv = [r["converged_solves_per_s"] or float("nan") for r in rs]
        ax.plot(b, conv, ls=":", marker="x", color=color, label=f"{label}, converged only")
        for r in rs:
            ax.annotate(
                f"{r['converged']}/{r['batch']} conv.",
                (r["batch"], r["solves_per_s"]),
                textcoords="offset points",
                xytext=(4, -11),
                fontsize=7,
                color=color,
            )
    styles = iter(["--", "-.", (0, (5, 1)), (0, (3, 1, 1, 1))])
    for (dev, nseg), rs in sorted(ipopt.items()):
        host = f"{rs[0].get('host_cpu', dev)}, N={nseg}"
        ser = max(r["ipopt_solves_per_s"] for r in rs)
        par = max(r.get("ipopt_parallel_solves_per_s") or 0 for r in rs)
        procs = rs[0].get("ipopt_processes")
        ls = next(styles)
        ax.axhline(ser, color="k", ls=ls, lw=1, label=f"IPOPT 1 core ({host})")
        if par:
            ax.axhline(par, color="gray", ls=ls, lw=1, label=f"IPOPT {procs} processes ({host})")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("batch size B (problems per solve_batch call)")
    ax.set_ylabel("solves / s")
    mesh = f"{a.segments} segments" if a.segments else "random-N"
    ax.set_title(f"Detumbling NLP ({mesh}, Hermite-Simpson), inner={a.inner}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
