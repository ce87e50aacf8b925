"""An installed copy of the package is complete: pip installs a copy of training/ into a scratch
folder, and every module of the source tree imports from there, outside the checkout."""
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

TRAINING = Path(__file__).resolve().parents[1]
PACKAGE = "dap_train"

IMPORT_ALL = r"""
import importlib, json, sys
from pathlib import Path
names = json.loads(sys.argv[1])
out = {}
for name in names:
    try:
        m = importlib.import_module(name)
        out[name] = str(Path(m.__file__).resolve())
    except Exception as e:  # reported, not raised: the test lists every module that fails
        out[name] = f"ERROR {type(e).__name__}: {e}"
print(json.dumps(out))
"""


def modules_under(root: Path) -> set[str]:
    """Dotted names of the modules (packages included) of the package under `root`."""
    names = set()
    for p in (root / PACKAGE).rglob("*.py"):
        if "__pycache__" in p.parts:
            continue
        parts = p.relative_to(root).with_suffix("").parts
        names.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def test_installed_copy_imports_every_module(tmp_path):
    # The build backend, used without build isolation (no network); Python 3.11's venv has it.
    # Missing, the test fails rather than skips: a skip would hide an incomplete package.
    assert importlib.util.find_spec("setuptools"), "setuptools is not installed in this environment"
    src = tmp_path / "src"  # a copy, so that the build leaves nothing in the checkout
    shutil.copytree(TRAINING, src, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build"))
    site = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
                        "--no-build-isolation", "--target", str(site), str(src)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr

    source = modules_under(TRAINING)
    installed = modules_under(site)
    assert f"{PACKAGE}.eval.open_loop.metrics" in source and f"{PACKAGE}.eval.closed_loop.harness" in source
    assert installed == source, (f"missing from the installed copy: {sorted(source - installed)}; "
                                 f"only in it: {sorted(installed - source)}")

    # Only the installed copy on the path (the interpreter brings its own site-packages); the
    # working directory is outside the source tree.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSAFEPATH")}
    env["PYTHONPATH"] = str(site)
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    r = subprocess.run([sys.executable, "-c", IMPORT_ALL, json.dumps(sorted(source))],
                       cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    files = json.loads(r.stdout.strip().splitlines()[-1])
    failed = {n: f for n, f in files.items() if f.startswith("ERROR")}
    assert not failed, failed
    site_root = site.resolve()
    outside = {n: f for n, f in files.items() if not Path(f).is_relative_to(site_root)}
    assert not outside, f"imported from outside the installed copy: {outside}"
    assert not any(Path(f).is_relative_to(TRAINING) for f in files.values())
