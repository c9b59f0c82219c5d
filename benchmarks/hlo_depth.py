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
    python benchmarks/hlo_depth.py --linear-solver cyclic --in-loop   # also `depth_in_loop`

The step is compiled on its own (`depth`), and with `--in-loop` also as the body of a
`while_loop`, as the solver runs it (`depth_in_loop`, `loop_depth`): there XLA's loop-invariant
code motion moves the work that depends on the parameters alone out of the body.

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


_BYTES = {"f64": 8, "s64": 8, "u64": 8, "c64": 8, "c128": 16, "f32": 4, "s32": 4, "u32": 4,
          "f16": 2, "bf16": 2, "s16": 2, "u16": 2, "s8": 1, "u8": 1, "pred": 1}  # fmt: skip
_SHAPE = re.compile(r"\b([a-z]+\d*)\[([\d,]*)\]")
# Data movement: no arithmetic.
_MOVE = _ZERO | {
    "broadcast", "reshape", "slice", "dynamic-slice", "dynamic-update-slice", "transpose",
    "copy", "concatenate", "pad", "reverse", "gather", "scatter", "convert", "bitcast-convert",
}  # fmt: skip


def _arrays(type_str: str) -> list[tuple[int, int]]:
    """[(elements, bytes per element)] of an HLO type (an array or a tuple of them)."""
    out = []
    for dt, dims in _SHAPE.findall(type_str):
        if dt in _BYTES:
            n = 1
            for d in filter(None, dims.split(",")):
                n *= int(d)
            out.append((n, _BYTES[dt]))
    return out


def _nbytes(type_str: str) -> int:
    return sum(n * b for n, b in _arrays(type_str))


class Work:
    """Arithmetic (flops) and memory traffic (bytes) of a computation, `while` loops counted
    their trip count times.  Bytes are counted per kernel (a fusion's operands and result,
    not its insides): an operand of a fusion that slices it (`dynamic-slice`) counts at most
    the result's size, and a fusion that updates a buffer in place (`dynamic-update-slice`)
    counts its update, not the buffer.  Flops: 2 M N K per dot, one per element of each other
    arithmetic op, n^3/3 per Cholesky, n^2 m per triangular solve, 2n^3/3 per LU; other custom
    calls count zero and are listed.  A rough count: XLA fuses differently per backend."""

    def __init__(self, text: str):
        self.comps, self.entry = parse(text)
        self.types = {}
        for line in text.splitlines():
            m = _INSTR.match(line)
            if m:
                op = _OPCODE.search(" " + m.group(3).split(", metadata=")[0])
                if op:
                    self.types[m.group(2)] = m.group(3)[: op.start()]
        self.memo = {}
        self.unknown = set()

    def of(self, comp: str, fused: bool = False) -> tuple[float, float]:
        key = (comp, fused)
        if key not in self.memo:
            f = b = 0.0
            for name, opcode, operands, attrs in self.comps.get(comp, []):
                df, db = self.cost(name, opcode, operands, attrs, fused)
                f, b = f + df, b + db
            self.memo[key] = (f, b)
        return self.memo[key]

    def _dims(self, name: str) -> list[int]:
        """The dimensions of an instruction's (first) array result."""
        found = _SHAPE.findall(self.types.get(name, ""))
        return [int(d) for d in found[0][1].split(",") if d] if found else []

    def _ops_in(self, comp: str) -> set[str]:
        return {op for _, op, _, _ in self.comps.get(comp, [])}

    def cost(self, name, opcode, operands, attrs, fused) -> tuple[float, float]:
        out_t = self.types.get(name, "")
        out_n = sum(n for n, _ in _arrays(out_t))
        io = (
            0.0 if fused else _nbytes(out_t) + sum(_nbytes(self.types.get(o, "")) for o in operands)
        )
        if opcode in _ZERO:
            return 0.0, 0.0
        if opcode == "while":
            inner = [self.of(c) for c in _called(attrs, "body") + _called(attrs, "condition")]
            m = re.search(r'"known_trip_count":\{"n":"(\d+)"\}', attrs)
            k = int(m.group(1)) if m else 1
            return k * sum(f for f, _ in inner), k * sum(b for _, b in inner)
        if opcode == "conditional":
            branches = _called(attrs, "branch_computations") or (
                _called(attrs, "true_computation") + _called(attrs, "false_computation")
            )
            return max((self.of(c) for c in branches), default=(0.0, 0.0))
        if opcode in ("call", "async-start"):
            parts = [
                self.of(c, fused) for c in _called(attrs, "to_apply") + _called(attrs, "calls")
            ]
            return sum(f for f, _ in parts), sum(b for _, b in parts)
        if opcode == "fusion":
            inner = _called(attrs, "calls")
            flops = sum(self.of(c, True)[0] for c in inner)
            ops = set().union(*(self._ops_in(c) for c in inner)) if inner else set()
            sizes = [_nbytes(self.types.get(o, "")) for o in operands]
            out_b = _nbytes(out_t)
            if "dynamic-update-slice" in ops and sizes:
                big = max(sizes)
                io = 2.0 * (sum(sizes) - big)  # the update is read and written in place
            elif "dynamic-slice" in ops or "gather" in ops:
                io = out_b + sum(min(s, out_b) for s in sizes)
            return flops, 0.0 if fused else io
        if opcode == "dot":
            dims = self._dims(operands[0]) if operands else []
            m = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", attrs)
            k = 1
            for i in (int(x) for x in (m.group(1).split(",") if m and m.group(1) else [])):
                k *= dims[i]
            return 2.0 * out_n * k, io
        if opcode in ("custom-call", "cholesky", "triangular-solve"):
            target = re.search(r'custom_call_target="([^"]+)"', attrs)
            target = target.group(1) if target else opcode
            dims = self._dims(operands[0]) if operands else []
            if len(dims) >= 2:
                n = dims[-1]
                batch = 1
                for d in dims[:-2]:
                    batch *= d
                if "potrf" in target or opcode == "cholesky":
                    return batch * n**3 / 3.0, io
                if "trsm" in target or opcode == "triangular-solve":
                    rhs = self.types.get(operands[1], "") if len(operands) > 1 else ""
                    rn = sum(x for x, _ in _arrays(rhs)) / max(batch, 1)
                    return batch * n * rn, io
                if "getrf" in target:
                    return batch * 2.0 * n**3 / 3.0, io
            self.unknown.add(target)
            return 0.0, io
        if opcode in _MOVE:
            return 0.0, io
        if opcode == "reduce":
            arr = _arrays(self.types.get(operands[0], "")) if operands else []
            return float(arr[0][0] if arr else 0), io
        return float(out_n), io

    def total(self) -> dict:
        f, b = self.of(self.entry)
        return {"flops": f, "bytes": b, "uncounted_custom_calls": sorted(self.unknown)}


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


def _step_program(
    segments: int, linear_solver: str, dtype: str, problem: str = "paper-4.1", options=None
):
    """The compiled program of one interior-point step (from the problem's first iterate)."""
    step, dyn = step_function(segments, linear_solver, dtype, problem, options)
    t0 = time.perf_counter()
    compiled = step.lower(dyn).compile(compiler_options=_default_pipeline())
    return compiled, time.perf_counter() - t0


def _parts(segments: int, linear_solver: str, dtype: str, problem: str, options):
    """(solver, the NLP's arrays and the rest, the first state's arrays and the rest): the
    problem as `kdto.solve` builds it, shapes only (nothing is evaluated)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import kdto
    from kdto import _solve as S

    jax.config.update("jax_enable_x64", True)
    ocp, params, guess = _problem(problem)
    import _common as C

    lin = C.linear_solver_of(linear_solver) or kdto.BlockCholesky()
    solver = kdto.InteriorPoint(linear_solver=lin, **(options or {}))
    jdt = jnp.float64 if dtype == "float64" else jnp.float32
    tr = S._transcription(segments, "hermite_simpson", None, jdt, ocp)
    setup = S._runtime_options(S._Setup(solver), dtype)  # as kdto.solve passes it
    ocp_c, p_c = S._cast(ocp, jdt), S._cast(params, jdt)
    guess = S._cast(S._check_guess(ocp, guess), jdt)
    scaling, z0 = S._prepare(ocp_c, p_c, guess, tr, setup)
    nlp = S._build_nlp(ocp_c, tr, p_c, scaling, lin)
    state = eqx.filter_eval_shape(solver.init, nlp, z0)  # shapes suffice to compile the step
    is_leaf = lambda x: eqx.is_array(x) or isinstance(x, jax.ShapeDtypeStruct)
    return solver, eqx.partition(nlp, is_leaf), eqx.partition(state, is_leaf), is_leaf


def step_function(
    segments: int, linear_solver: str, dtype: str, problem: str = "paper-4.1", options=None
):
    """(the jitted step, its array arguments): one interior-point step of the problem, from its
    first iterate, as `kdto.solve` builds the NLP (shapes only; nothing is evaluated)."""
    import equinox as eqx
    import jax

    solver, (dn, sn), (ds, ss), _ = _parts(segments, linear_solver, dtype, problem, options)
    step = lambda d: solver.step(eqx.combine(d[0], sn), eqx.combine(d[1], ss))
    return jax.jit(step), (dn, ds)


def loop_depth(
    segments: int, linear_solver: str, dtype: str, problem: str = "paper-4.1", options=None
) -> int:
    """The depth of one step as the solver runs it: the step as the body of a `while_loop` with
    a runtime trip count (the NLP loop-invariant, as in `kdto.solve`), compiled, and the
    deepest loop's body plus condition counted (`loop_body_depth`).  XLA's loop-invariant code
    motion moves what depends on the parameters alone (paper-4.1: the arms' reach geometry)
    out of that body, so this is at most the standalone step's count."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    solver, (dn, sn), (ds, ss), is_leaf = _parts(segments, linear_solver, dtype, problem, options)

    def loop(dn, ds, k):
        nlp = eqx.combine(dn, sn)

        def body(c):
            i, d = c
            st = solver.step(nlp, eqx.combine(d, ss))
            return i + 1, eqx.partition(st, is_leaf)[0]

        return jax.lax.while_loop(lambda c: c[0] < k, body, (jnp.int32(0), ds))[1]

    k = jax.ShapeDtypeStruct((), jnp.int32)
    compiled = jax.jit(loop).lower(dn, ds, k).compile(compiler_options=_default_pipeline())
    return loop_body_depth(compiled.as_text())


def loop_body_depth(text: str) -> int:
    """The depth of the entry computation's deepest `while` loop, body plus condition, once."""
    comps, entry = parse(text)
    dp = Depth(comps)
    loops = [
        _called(attrs, "body") + _called(attrs, "condition")
        for _, op, _, attrs in comps[entry]
        if op == "while"
    ]
    return max((sum(dp.of(c) for c in parts) for parts in loops), default=0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", choices=["paper-4.1", "block"], default="paper-4.1")
    ap.add_argument("--segments", type=int, nargs="+", default=[50])
    ap.add_argument("--linear-solver", choices=["scan", "cyclic", "cyclic-inverse", "riccati"],
                    nargs="+", default=["scan"])  # fmt: skip
    ap.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    ap.add_argument("--ipm-options", default="{}",
                    help='more InteriorPoint fields, JSON (e.g. \'{"barrier_update": "monotone"}\')')  # fmt: skip
    ap.add_argument("--in-loop", action="store_true",
                    help="also the step's depth inside the solver's loop (`loop_depth`)")  # fmt: skip
    ap.add_argument("--out", type=Path, help="write the rows to this JSON file (a list of rows)")
    args = ap.parse_args(argv)
    options = json.loads(args.ipm_options)
    rows = []
    for segments in args.segments:
        for linear_solver in args.linear_solver:
            compiled, seconds = _step_program(
                segments, linear_solver, args.dtype, args.problem, options
            )
            row = {
                "what": f"one kdto.InteriorPoint step, {args.problem}, Hermite-Simpson",
                "segments": segments,
                "linear_solver": linear_solver,
                "dtype": args.dtype,
                **({"ipm_options": options} if options else {}),
                "xla_pipeline": "XLA's defaults (xla_cpu_use_fusion_emitters=true for this compile)",
                **depth_of_hlo(text := compiled.as_text()),
                **Work(text).total(),
                "compile_s": round(seconds, 2),
            }
            if args.in_loop:
                row["depth_in_loop"] = loop_depth(
                    segments, linear_solver, args.dtype, args.problem, options
                )
            print(json.dumps(row), flush=True)
            rows.append(row)
    if args.out is not None:
        from kdto import io

        key = lambda r: (r.get("what"), r.get("segments"), r.get("linear_solver"), r.get("dtype"),
                         json.dumps(r.get("ipm_options", {}), sort_keys=True))  # fmt: skip
        old = io.read_json(args.out) if args.out.exists() else []
        new = {key(r) for r in rows}
        io.write_json(args.out, [r for r in old if key(r) not in new] + rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
