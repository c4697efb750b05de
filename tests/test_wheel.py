"""The built wheel works on its own: installed into a fresh venv, run from outside the repository, it finds
its default config and the ONNX refiner inside the package (no models/ or config/ beside it)."""
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("tracker", "devices", "models", "config", "pyproject.toml", "setup.py", "MANIFEST.in", "README.md")


@pytest.mark.wheel
def test_wheel_in_a_fresh_venv_runs_from_anywhere(tmp_path):
    src = tmp_path / "src"   # a copy, so the build leaves nothing in the checkout
    for name in SOURCES:
        (shutil.copytree if (ROOT / name).is_dir() else shutil.copy)(
            ROOT / name, src / name, **({"ignore": shutil.ignore_patterns("__pycache__")}
                                        if (ROOT / name).is_dir() else {}))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "ANY6D_MODELS")}
    env.update(DEPTHAI_TELEMETRY="0", ANY6D_CACHE=str(tmp_path / "cache"), PIP_DISABLE_PIP_VERSION_CHECK="1")

    def check(cmd, **kw):
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240, **kw)
        assert r.returncode == 0, f"{cmd}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
        return r

    check([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-q",
           "-w", str(tmp_path / "dist")])
    wheel = next((tmp_path / "dist").glob("any6d-*.whl"))
    venv = tmp_path / "venv"
    check([sys.executable, "-m", "venv", "--system-site-packages", str(venv)])
    py = venv / "bin" / "python"
    # the dependencies come from this test's environment (no download); its own any6d install does not:
    # a path listed in a .pth file is added to sys.path, but the .pth files inside it are not run
    site = Path(check([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]).stdout.strip())
    deps = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (site / "_test_deps.pth").write_text("\n".join(sorted(deps)) + "\n")
    check([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)])

    work = tmp_path / "elsewhere"
    work.mkdir()
    where = check([str(py), "-c", "import tracker; print(tracker.__file__)"], cwd=work).stdout.strip()
    assert Path(where).is_relative_to(venv)
    r = check([str(venv / "bin" / "any6d"), "run", "--source",
               "synthetic:object=shape:blob:3,frames=4,width=320,height=240,fx=300", "--shape", "depth",
               "--mask", "recording", "--frames", "3", "--no-zenoh", "--no-video", "--no-progress", "--out", "o"],
              cwd=work)
    summary = json.loads(r.stdout[r.stdout.index("{"):])
    assert summary["frames"] == 3 and "refiner_infer" in summary["stages_ms_p50"]   # the shipped refiner ran
    poses = [json.loads(ln) for ln in (work / "o" / "poses.jsonl").read_text().splitlines()]
    assert len(poses) == 3 and {p["object"] for p in poses} == {"blob_3"}
