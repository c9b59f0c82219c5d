"""The sequential depth of one solver iteration, counted from the compiled HLO: a latency proxy
that needs no GPU (issue 19, goal 6).

An accelerator runs an XLA program kernel by kernel; a kernel waits for the ones whose results
it reads.  The depth of a computation is its longest dependency chain, counting one for each
instruction that becomes a kernel (a fusion, a custom call such as a LAPACK/cuSOLVER
factorization, a dot, a sort, ...; parameters, constants, tuples, bitcasts and
get-tuple-elements count zero), where a `while` counts its trip count times the depth of its
body plus its condition (XLA's `known_trip_count`; a loop whose trip count is data-dependent,
such as a line search, counts its body once and is reported separately), and a `conditional`
the deepest branch.  On a GPU each such kernel is at least a launch (~2-5 us) plus a
round-trip through memory, so the depth bounds the latency of an iteration from below.

    python benchmarks/hlo_depth.py                      # interior point, paper-4.1, 50 segments
    python benchmarks/hlo_depth.py --linear-solver cyclic
    python benchmarks/hlo_depth.py --out benchmarks/results/hlo_depth.json

The HLO is XLA:CPU's (the machine this runs on); a GPU's fusion decisions differ in detail but
not in the dependency structure that sets the depth.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

_ZERO = {
    "parameter", "constant", "tuple", "get-tuple-element", "bitcast", "iota", "after-all",
    "partition-id", "replica-id", "opt-barrier", "add-dependency", "domain",
}  # fmt: skip
_HEADER = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s*\(.*\)\s*->\s*.*\{\s*$")
_INSTR = re.compile(r"^\s*(ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_OPCODE = re.compile(r"\s([a-z][\w\-]*)\(")
_REF = re.compile(r"%([\w.\-]+)")


def parse(text: str) -> tuple[dict, str]:
    """{computation: [(name, opcode, operands, attrs)]} and the entry computation's name."""
    comps, entry, cur = {}, None, None
    for line in text.splitlines():
        h = _HEADER.match(line)
        if h and not line.startswith(" "):
            cur = h.group(2)
            comps[cur] = []
            if h.group(1):
                entry = cur
            continue
        if cur is None or line.strip() == "}":
            continue
        m = _INSTR.match(line)
        if not m:
            continue
        name, rest = m.group(2), m.group(3)
        # The type comes first (possibly a tuple with spaces); the opcode is the first
        # "word(" after it.
        op = _OPCODE.search(" " + rest.split(", metadata=")[0])
        if not op:
            continue
        opcode = op.group(1)
        start = op.end()
        depth, i = 1, start
        while i < len(rest) and depth:
            depth += {"(": 1, ")": -1}.get(rest[i], 0)
            i += 1
        operands = _REF.findall(rest[start : i - 1])
        comps[cur].append((name, opcode, operands, rest[i:]))
    return comps, entry


def _called(attrs: str, key: str) -> list[str]:
    m = re.search(key + r"=\{?([%\w.\-, ]+)\}?", attrs)
    return [c.strip().lstrip("%") for c in m.group(1).split(",")] if m else []


class Depth:
    def __init__(self, comps):
        self.comps = comps
        self.memo = {}
        self.dynamic_loops = 0
        self.kernels = 0

    def of(self, comp: str) -> int:
        if comp in self.memo:
            return self.memo[comp]
        d = {}
        for name, opcode, operands, attrs in self.comps.get(comp, []):
            before = max((d.get(o, 0) for o in operands), default=0)
            d[name] = before + self.cost(opcode, attrs)
        self.memo[comp] = out = max(d.values(), default=0)
        return out

    def cost(self, opcode: str, attrs: str) -> int:
        if opcode in _ZERO:
            return 0
        if opcode == "while":
            body = _called(attrs, "body")
            cond = _called(attrs, "condition")
            inner = sum(self.of(c) for c in body + cond)
            m = re.search(r'"known_trip_count":\{"n":"(\d+)"\}', attrs)
            if m:
                return int(m.group(1)) * inner
            self.dynamic_loops += 1
            return inner
        if opcode == "conditional":
            branches = _called(attrs, "branch_computations") or (
                _called(attrs, "true_computation") + _called(attrs, "false_computation")
            )
            return 1 + max((self.of(b) for b in branches), default=0)
        if opcode in ("call", "async-start"):
            return sum(self.of(c) for c in _called(attrs, "to_apply") + _called(attrs, "calls"))
        # fusion, custom-call, dot, sort, scatter, ...: one kernel.
        return 1


def depth_of_hlo(text: str) -> dict:
    comps, entry = parse(text)
    dp = Depth(comps)
    total = dp.of(entry)
    kernels = sum(1 for instrs in comps.values() for _, op, _, _ in instrs if op not in _ZERO)
    return {
        "depth": total,
        "data_dependent_loops": dp.dynamic_loops,
        "instructions_not_free": kernels,
        "computations": len(comps),
    }


def _step_program(segments: int, linear_solver: str, dtype: str):
    """The compiled program of one interior-point step on paper-4.1 (and its input)."""
    import jax
    import jax.numpy as jnp

    import kdto
    import kdto.detumble
    from kdto import _solve as S

    jax.config.update("jax_enable_x64", True)
    sc = kdto.detumble.scenarios.get("paper-4.1")
    ocp = kdto.detumble.problem.detumble_ocp(sc.config)
    params = sc.params
    lin = {"cyclic": kdto.CyclicReduction(), "riccati": kdto.Riccati(refinement_steps=1)}.get(
        linear_solver, kdto.BlockCholesky()
    )
    solver = kdto.InteriorPoint(linear_solver=lin)
    jdt = jnp.float64 if dtype == "float64" else jnp.float32
    tr = S._transcription(segments, "hermite_simpson", None, jdt, ocp)
    setup = S._Setup(solver)
    ocp_c, p_c = S._cast(ocp, jdt), S._cast(params, jdt)
    guess = S._cast(kdto.detumble.problem.default_guess(params), jdt)
    scaling, z0 = S._prepare(ocp_c, p_c, guess, tr, setup)
    nlp = S._build_nlp(ocp_c, tr, p_c, scaling, lin)
    state = solver.init(nlp, z0)

    import equinox as eqx

    dyn, static = eqx.partition((nlp, state), eqx.is_array)
    step = jax.jit(lambda d: solver.step(*eqx.combine(d, static)))
    t0 = time.perf_counter()
    compiled = step.lower(dyn).compile()
    return compiled, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--linear-solver", choices=["scan", "cyclic", "riccati"], default="scan")
    ap.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    ap.add_argument("--out", type=Path, help="write the row to this JSON file (a list of rows)")
    args = ap.parse_args(argv)
    compiled, seconds = _step_program(args.segments, args.linear_solver, args.dtype)
    row = {
        "what": "one kdto.InteriorPoint step, paper-4.1, Hermite-Simpson",
        "segments": args.segments,
        "linear_solver": args.linear_solver,
        "dtype": args.dtype,
        **depth_of_hlo(compiled.as_text()),
        "compile_s": round(seconds, 2),
    }
    print(json.dumps(row))
    if args.out is not None:
        from kdto import io

        rows = io.read_json(args.out) if args.out.exists() else []
        rows = [
            r for r in rows
            if (r.get("segments"), r.get("linear_solver"), r.get("dtype"))
            != (row["segments"], row["linear_solver"], row["dtype"])
        ] + [row]  # fmt: skip
        io.write_json(args.out, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
