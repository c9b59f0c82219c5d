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
    python benchmarks/hlo_depth.py --problem block --segments 8 16 --linear-solver scan cyclic

The HLO is XLA:CPU's (the machine this runs on) with XLA's default pipeline: where kdto's CPU
code generator flag is in `XLA_FLAGS` (`kdto.config.cpu_codegen_flags`, which `import kdto`
adds on jaxlib 0.10), the step is compiled with it undone (`compiler_options`).  The flag is
CPU-only (a GPU never gets it), and it changes the HLO, not just the code: XLA:CPU's older
emitter expands every scatter into a sequential loop (a scatter-add of the segments onto the
collocation points becomes a loop of 150 steps), which would dominate the count and says
nothing about a GPU.  A GPU's fusion decisions differ in detail from XLA:CPU's default ones,
but not in the dependency structure that sets the depth.
`--problem block` is a two-state double integrator (the CI test, `tests/test_hlo_depth.py`).
"""

from __future__ import annotations

import argparse
import json
import os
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
        start = op.end() - 1  # `op` matched " " + rest: back to rest's index after "("
        depth, i = 1, start
        while i < len(rest) and depth:
            depth += {"(": 1, ")": -1}.get(rest[i], 0)
            i += 1
        operands = _REF.findall(rest[start : i - 1])
        comps[cur].append((name, opcode, operands, rest[i:]))
    return comps, entry


def _called(attrs: str, key: str) -> list[str]:
    # `calls=%a` or `branch_computations={%a, %b}`: names start with "%" (the next attribute's
    # name, after ", ", does not).
    m = re.search(key + r"=\{?(%[\w.\-]+(?:,\s*%[\w.\-]+)*)\}?", attrs)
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


def _default_pipeline() -> dict | None:
    """XLA options that undo kdto's CPU code generator flag for this compile, when the process
    runs with it (module docstring), so that the count is the default pipeline's in any
    process: a test's, whose kdto already set `XLA_FLAGS`, too."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    if "--xla_cpu_use_fusion_emitters=false" in flags:
        return {"xla_cpu_use_fusion_emitters": True}
    return None


def _problem(name: str):
    """(ocp, params, guess) of a named problem: paper-4.1, or `block` (rest to rest in T = 1,
    min u^2; a tiny problem for CI)."""
    import jax.numpy as jnp

    import kdto

    if name == "block":
        ocp = kdto.OCP(
            dynamics=lambda t, x, u, p: jnp.stack([x[1], u[0]]),
            running_cost=lambda t, x, u, p: u[0] ** 2,
            x0=[0.0, 0.0], xT=[1.0, 0.0], time_bounds=(1.0, 1.0), num_controls=1,
        )  # fmt: skip
        return ocp, {}, None
    import kdto.detumble

    sc = kdto.detumble.scenarios.get(name)
    ocp = kdto.detumble.problem.detumble_ocp(sc.config)
    return ocp, sc.params, kdto.detumble.problem.default_guess(sc.params)


def _step_program(segments: int, linear_solver: str, dtype: str, problem: str = "paper-4.1"):
    """The compiled program of one interior-point step (from the problem's first iterate)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import kdto
    from kdto import _solve as S

    jax.config.update("jax_enable_x64", True)
    ocp, params, guess = _problem(problem)
    lin = {"cyclic": kdto.CyclicReduction(), "riccati": kdto.Riccati(refinement_steps=1)}.get(
        linear_solver, kdto.BlockCholesky()
    )
    solver = kdto.InteriorPoint(linear_solver=lin)
    jdt = jnp.float64 if dtype == "float64" else jnp.float32
    tr = S._transcription(segments, "hermite_simpson", None, jdt, ocp)
    setup = S._Setup(solver)
    ocp_c, p_c = S._cast(ocp, jdt), S._cast(params, jdt)
    guess = S._cast(S._check_guess(ocp, guess), jdt)
    scaling, z0 = S._prepare(ocp_c, p_c, guess, tr, setup)
    nlp = S._build_nlp(ocp_c, tr, p_c, scaling, lin)
    state = eqx.filter_eval_shape(solver.init, nlp, z0)  # shapes suffice to compile the step
    is_leaf = lambda x: eqx.is_array(x) or isinstance(x, jax.ShapeDtypeStruct)
    dyn, static = eqx.partition((nlp, state), is_leaf)
    step = jax.jit(lambda d: solver.step(*eqx.combine(d, static)))
    t0 = time.perf_counter()
    compiled = step.lower(dyn).compile(compiler_options=_default_pipeline())
    return compiled, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", choices=["paper-4.1", "block"], default="paper-4.1")
    ap.add_argument("--segments", type=int, nargs="+", default=[50])
    ap.add_argument("--linear-solver", choices=["scan", "cyclic", "riccati"], nargs="+",
                    default=["scan"])  # fmt: skip
    ap.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    ap.add_argument("--out", type=Path, help="write the rows to this JSON file (a list of rows)")
    args = ap.parse_args(argv)
    rows = []
    for segments in args.segments:
        for linear_solver in args.linear_solver:
            compiled, seconds = _step_program(segments, linear_solver, args.dtype, args.problem)
            row = {
                "what": f"one kdto.InteriorPoint step, {args.problem}, Hermite-Simpson",
                "segments": segments,
                "linear_solver": linear_solver,
                "dtype": args.dtype,
                "xla_pipeline": "XLA's defaults (xla_cpu_use_fusion_emitters=true for this compile)",
                **depth_of_hlo(compiled.as_text()),
                "compile_s": round(seconds, 2),
            }
            print(json.dumps(row), flush=True)
            rows.append(row)
    if args.out is not None:
        from kdto import io

        key = lambda r: (r.get("what"), r.get("segments"), r.get("linear_solver"), r.get("dtype"))
        old = io.read_json(args.out) if args.out.exists() else []
        new = {key(r) for r in rows}
        io.write_json(args.out, [r for r in old if key(r) not in new] + rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
