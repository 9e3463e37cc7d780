"""Execute the example notebooks, in place, so that they are committed with their outputs.

Usage::

    python -m jslug.tools.notebooks                      # every notebook in notebooks/
    python -m jslug.tools.notebooks notebooks/02_holdup.ipynb --set RESULT_FILE='"run.h5"'
    python -m jslug.tools.notebooks --no-write           # execute only (a check)

Each notebook has a first code cell tagged ``parameters`` (``PAPER_RESOLUTION``,
``RESULT_FILE``, ...). ``--set NAME=VALUE`` (VALUE a Python literal) adds a cell tagged
``injected-parameters`` after it for that execution, the convention papermill uses; the
injected cell is not written back, so a committed notebook keeps its own defaults. The
test suite hands the notebooks its own runs this way. Progress-bar widgets are dropped from
the written outputs (a static page shows only their first frame), and the kernel runs in a
temporary folder (``--cwd`` to choose one), so the files a notebook writes do not land in
the repository. Needs nbformat and nbclient (``pip install "jslug[dev]"``).
"""
from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

PARAMETERS_TAG = "parameters"
INJECTED_TAG = "injected-parameters"


def _need():
    try:
        import nbclient  # noqa: F401
        import nbformat  # noqa: F401
    except ImportError as e:  # pragma: no cover - the message is the point
        raise SystemExit(f"jslug.tools.notebooks needs nbformat and nbclient ({e}): "
                         'pip install "jslug[dev]"') from None


def default_notebooks() -> list[Path]:
    """The notebooks of the repository's ``notebooks/`` folder, sorted."""
    root = Path(__file__).resolve().parents[2] / "notebooks"
    return sorted(root.glob("*.ipynb"))


def parameters_index(nb) -> int:
    """Index of the cell tagged ``parameters``; ValueError naming the fix when there is none."""
    for i, c in enumerate(nb.cells):
        if c.cell_type == "code" and PARAMETERS_TAG in c.get("metadata", {}).get("tags", []):
            return i
    raise ValueError("the notebook has no code cell tagged 'parameters': tag its first code cell "
                     "(cell metadata {\"tags\": [\"parameters\"]})")


def inject(nb, parameters: dict):
    """A copy of ``nb`` with a cell assigning ``parameters`` after its parameters cell.

    Every name must be assigned in the parameters cell (a misspelt name would otherwise be
    ignored silently).
    """
    import copy

    import nbformat
    nb = copy.deepcopy(nb)
    i = parameters_index(nb)
    declared = {t.id for node in ast.parse(nb.cells[i].source).body if isinstance(node, ast.Assign)
                for t in node.targets if isinstance(t, ast.Name)}
    unknown = sorted(set(parameters) - declared)
    if unknown:
        raise ValueError(f"unknown notebook parameter(s) {', '.join(unknown)}; the parameters cell "
                         f"assigns: {', '.join(sorted(declared)) or 'nothing'}")
    src = "# injected by jslug.tools.notebooks\n" + "".join(f"{k} = {v!r}\n" for k, v in parameters.items())
    cell = nbformat.v4.new_code_cell(src, metadata={"tags": [INJECTED_TAG]})
    nb.cells.insert(i + 1, cell)
    return nb


def execute(path, parameters: dict | None = None, *, write: bool = True, timeout: int = 1800,
            cwd=None, kernel_name: str = "python3"):
    """Execute one notebook and return it (a ``nbformat.NotebookNode``) with its outputs.

    Args:
        path: the ``.ipynb`` file.
        parameters: values set after the parameters cell for this execution only.
        write: write the executed notebook back to ``path`` (without the injected cell).
        timeout: seconds allowed per cell.
        cwd: working directory of the kernel (default: a temporary folder, removed afterwards).
    Raises:
        nbclient.exceptions.CellExecutionError: a cell raised; the message holds its traceback.
    """
    _need()
    import nbformat
    from nbclient import NotebookClient
    import tempfile
    path = Path(path)
    nb = nbformat.read(path, as_version=4)
    run = inject(nb, parameters) if parameters else nb
    with tempfile.TemporaryDirectory(prefix="jslug-notebook-") as tmp:
        NotebookClient(run, timeout=timeout, kernel_name=kernel_name,
                       resources={"metadata": {"path": str(cwd or tmp)}}).execute()
    if write:
        keep = nbformat.v4.new_notebook(metadata=run.metadata)
        keep.cells = [c for c in run.cells if INJECTED_TAG not in c.get("metadata", {}).get("tags", [])]
        nbformat.write(strip_widgets(keep), path)
    return run


WIDGET_MIME = "application/vnd.jupyter.widget-view+json"


def strip_widgets(nb):
    """Drop the widget outputs (progress bars) of an executed notebook, in place; returns it."""
    for c in nb.cells:
        if c.cell_type == "code":
            c.outputs = [o for o in c.get("outputs", []) if WIDGET_MIME not in o.get("data", {})]
    nb.metadata.pop("widgets", None)
    return nb


def errors(nb) -> list:
    """Error outputs of an executed notebook."""
    return [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]


def _parse_set(items):
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name.isidentifier():
            raise SystemExit(f"--set expects NAME=VALUE (VALUE a Python literal), got {item!r}")
        try:
            out[name] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            raise SystemExit(f"--set {name}: {value!r} is not a Python literal (quote strings: "
                             f"{name}='\"text\"')") from None
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jslug.tools.notebooks", description=__doc__.split("\n")[0])
    ap.add_argument("notebooks", nargs="*", help="notebooks to execute (default: all in notebooks/)")
    ap.add_argument("--set", action="append", metavar="NAME=VALUE", help="set a parameter for this execution")
    ap.add_argument("--no-write", action="store_true", help="execute without writing the outputs back")
    ap.add_argument("--timeout", type=int, default=1800, help="seconds per cell (default 1800)")
    ap.add_argument("--cwd", default=None, help="working folder of the kernels (default: a temporary one)")
    args = ap.parse_args(argv)
    params = _parse_set(args.set)
    paths = [Path(p) for p in args.notebooks] or default_notebooks()
    if not paths:
        print("no notebooks found: run this from a clone of the repository, or name the notebooks", file=sys.stderr)
        return 2
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        print(f"no such notebook: {', '.join(missing)}", file=sys.stderr)
        return 2
    failed = 0
    for p in paths:
        print(f"executing {p} ...", flush=True)
        try:
            execute(p, params, write=not args.no_write, timeout=args.timeout, cwd=args.cwd)
        except Exception as e:  # report every notebook, then fail
            failed += 1
            print(f"  failed: {type(e).__name__}: {str(e)[-2000:]}", file=sys.stderr)
        else:
            print("  ok" + ("" if args.no_write else " (outputs written)"), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
