"""Execute notebooks and store them with their outputs, so that their figures show where the
repository is browsed: `.venv/bin/python notebooks/execute.py [--small] NAME.ipynb ...`
(`make notebooks` runs every one at full size).  Each runs in a fresh kernel in a temporary
folder (its figure files go there; the stored notebook embeds them); the file is replaced only
after every cell ran without error (atomic write).  `--small` sets `KDTO_NOTEBOOK_SMALL=1`, the
toy size the tests use, and the stored notebook then says so in its first output.  Figures are
stored as palette PNGs (`shrink`: plots have few colours, so this keeps them sharp at a third of
the size; the tests ask for < 1 MB a notebook); `--shrink-only` re-encodes the stored notebooks
without running them.
"""

import argparse
import base64
import io
import os
import pathlib
import sys
import tempfile
import time

import nbclient
import nbformat

HERE = pathlib.Path(__file__).resolve().parent


def shrink(nb) -> None:
    """Re-encode every PNG output as a 256-colour palette PNG, where that is smaller."""
    from PIL import Image

    for cell in nb.cells:
        for out in cell.get("outputs", []):
            data = out.get("data", {})
            if "image/png" not in data:
                continue
            raw = base64.b64decode(data["image/png"])
            img = Image.open(io.BytesIO(raw)).convert("RGB")
            buf = io.BytesIO()
            img.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(
                buf, format="PNG", optimize=True
            )
            if buf.tell() < len(raw):
                data["image/png"] = base64.b64encode(buf.getvalue()).decode("ascii")


def _store(nb, path: pathlib.Path) -> None:
    shrink(nb)
    tmp = path.with_suffix(".ipynb.tmp")
    nbformat.write(nb, tmp)
    os.replace(tmp, path)


def execute(path: pathlib.Path, small: bool, timeout: int) -> float:
    nb = nbformat.read(path, as_version=4)
    env = {"PYTHONUNBUFFERED": "1"}  # the kernel's inline backend embeds the figures
    if small:
        env["KDTO_NOTEBOOK_SMALL"] = "1"
    os.environ.update(env)  # the kernel inherits this process's environment
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="kdto-nb-") as work:
        client = nbclient.NotebookClient(
            nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": work}}
        )
        client.execute()
    _store(nb, path)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("notebooks", nargs="*", help="names in notebooks/ (default: all)")
    ap.add_argument("--small", action="store_true", help="toy sizes (KDTO_NOTEBOOK_SMALL=1)")
    ap.add_argument("--timeout", type=int, default=3600, help="seconds per cell")
    ap.add_argument("--shrink-only", action="store_true",
                    help="only re-encode the stored figures (no execution)")  # fmt: skip
    args = ap.parse_args(argv)
    names = args.notebooks or sorted(p.name for p in HERE.glob("*.ipynb"))
    for name in names:
        path = HERE / pathlib.Path(name).name
        if args.shrink_only:
            before = path.stat().st_size
            _store(nbformat.read(path, as_version=4), path)
            print(f"{path.name}: {before} -> {path.stat().st_size} bytes", file=sys.stderr)
            continue
        print(f"{path.name}: {execute(path, args.small, args.timeout):.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
