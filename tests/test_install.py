"""A non-editable install (``pip install .``) into a fresh venv finds its table configs (package
data through importlib.resources) and runs ``amb sim`` from an unrelated folder.

The venv borrows the dependencies (ROS 2 wheels, numpy, scipy) of the test's own environment
through a .pth file, so nothing is downloaded; the project itself is built into a wheel and
installed into the new venv, whose site-packages come first.
"""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_non_editable_install_runs_amb_sim_from_another_folder(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=120)
    python = venv / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; "
                                "print(sysconfig.get_paths()['purelib'])"], check=True,
                               capture_output=True, text=True).stdout.strip())
    deps = sysconfig.get_paths()["purelib"]
    (site / "borrowed_dependencies.pth").write_text(f"import site; site.addsitedir({deps!r})\n")
    source = tmp_path / "source"  # setuptools builds in the source tree: a copy keeps it clean
    shutil.copytree(ROOT / "src", source / "src",
                    ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    install = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                              "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
                              str(source)], capture_output=True, text=True, timeout=300)
    assert install.returncode == 0, install.stdout + install.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run([str(python), "-c", "import amb_model, amb_model.configs as c; "
                            "print(amb_model.__file__); print(c.DEFAULT_CONFIG)"],
                           capture_output=True, text=True, cwd=elsewhere, env=env, timeout=60)
    assert where.returncode == 0, where.stderr
    module_file, config = where.stdout.split()
    assert module_file.startswith(str(site)) and config.startswith(str(site)), where.stdout
    run = subprocess.run([str(venv / "bin" / "amb"), "sim", "--config", "rtp2", "--duration",
                          "0.1", "--ref-step", "10e-6"], capture_output=True, text=True,
                         cwd=elsewhere, env=env, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads(run.stdout)
    assert summary["outcome"] == "stable" and summary["table"].startswith(str(site))
