"""Execute notebooks and store them with their outputs, so that their figures show where the
repository is browsed: `.venv/bin/python notebooks/execute.py [--small] NAME.ipynb ...`
(`make notebooks` runs every one at full size).  Each runs in a fresh kernel in a temporary
folder (its figure files go there; the stored notebook embeds them); the file is replaced only
after every cell ran without error (atomic write).  `--small` sets `KDTO_NOTEBOOK_SMALL=1`, the
toy size the tests use, and the stored notebook then says so in its first output.
"""

import argparse
import os
import pathlib
import sys
import tempfile
import time

import nbclient
import nbformat

HERE = pathlib.Path(__file__).resolve().parent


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
    tmp = path.with_suffix(".ipynb.tmp")
    nbformat.write(nb, tmp)
    os.replace(tmp, path)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("notebooks", nargs="*", help="names in notebooks/ (default: all)")
    ap.add_argument("--small", action="store_true", help="toy sizes (KDTO_NOTEBOOK_SMALL=1)")
    ap.add_argument("--timeout", type=int, default=3600, help="seconds per cell")
    args = ap.parse_args(argv)
    names = args.notebooks or sorted(p.name for p in HERE.glob("*.ipynb"))
    for name in names:
        path = HERE / pathlib.Path(name).name
        print(f"{path.name}: {execute(path, args.small, args.timeout):.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
