"""v2c installed from its wheel, not from the checkout: the wheel is built from a copy of the files a release
ships, installed into a fresh virtual environment outside the checkout, and the tour's commands run from it in a
temp folder (sample, SSv2 build, predict, export, and the review page with a clip's video).

The fresh environment gets the dependencies, not v2c, from the test's own environment: a ``.pth`` file lists that
environment's site-packages folders, whose own ``.pth`` files (the editable install's finder among them) are not
run from there, so the only ``v2c_data`` it can import is the wheel's; the test checks that it does.

Regression for issue 35: package data (the annotations, the review page's static files) missing from the wheel."""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from demo_check import check_review, stop

from v2c_data.testing import free_port

ROOT = Path(__file__).resolve().parents[1]
RELEASED = ["pyproject.toml", "README.md", "LICENSE", "v2c_data", "annotations"]  # what the wheel is built from
PACKAGE_DATA = ["v2c_data/annotations/objects.yaml", "v2c_data/annotations/ssv2_templates.csv",
                "v2c_data/annotations/ssv2_templates_broad.csv", "v2c_data/review/static/review.js",
                "v2c_data/review/static/review.css"]  # fmt: skip


def run(args: list, cwd: Path, env: dict, timeout: float = 300) -> subprocess.CompletedProcess:
    result = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, f"{args}: exit {result.returncode}\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
    return result


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict:
    """Build the wheel, install it into a fresh venv; return its paths and a clean environment for its commands."""
    tmp = tmp_path_factory.mktemp("wheel")
    source = tmp / "source"  # a copy, so that the build writes nothing into the checkout (build/, *.egg-info)
    source.mkdir()
    for name in RELEASED:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, source / name, symlinks=True,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))  # fmt: skip
        else:
            shutil.copy2(path, source / name)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", tmp / "dist", source], tmp, env)
    (wheel,) = (tmp / "dist").glob("v2c_data-*.whl")

    venv = tmp / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", venv], tmp, env)
    python = venv / "bin" / "python"
    purelib = Path(run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp, env)
                   .stdout.strip())  # fmt: skip
    paths = sysconfig.get_paths()
    shared = dict.fromkeys([*site.getsitepackages(), paths["purelib"], paths["platlib"]])
    (purelib / "test-dependencies.pth").write_text("".join(f"{p}\n" for p in shared if Path(p).is_dir()))
    run([sys.executable, "-m", "pip", "--python", python, "install", "--quiet", "--no-deps", "--no-index", wheel],
        tmp, env)  # fmt: skip
    work = tmp / "work"
    work.mkdir()
    return {"wheel": wheel, "python": python, "v2c": venv / "bin" / "v2c", "work": work, "env": env}


def test_the_wheel_carries_the_package_data(installed):
    names = set(zipfile.ZipFile(installed["wheel"]).namelist())
    missing = [name for name in PACKAGE_DATA if name not in names]
    assert not missing, f"{installed['wheel'].name} lacks {missing}"
    assert not any(name.startswith(("tests/", "benchmarks/", "docs/")) for name in names)


def test_the_installed_v2c_is_the_wheel_s_not_the_checkout_s(installed):
    code = ("import sys, v2c_data, v2c_data.review.app, v2c_data.objects as o; "
            "print(v2c_data.__file__); print(v2c_data.__version__); print(o.normalize('a water bottle').name)")
    out = run([installed["python"], "-c", code], installed["work"], installed["env"]).stdout.split()
    venv = installed["python"].parent.parent
    assert Path(out[0]).is_relative_to(venv) and not Path(out[0]).is_relative_to(ROOT), out[0]
    assert out[1] == installed["wheel"].name.split("-")[1] and out[2] == "bottle"


def test_the_tour_runs_from_the_installed_wheel(installed):
    v2c, work, env = installed["v2c"], installed["work"], installed["env"]
    assert "sample written to ws/sources/ssv2" in run([v2c, "sample", "ws"], work, env).stdout
    src = work / "ws" / "sources" / "ssv2"
    build = run([v2c, "ssv2", "build", "--workspace", "ws", "--labels", src / "labels.json", "--train",
                 src / "train.json", "--validation", src / "validation.json", "--test", src / "test.json",
                 "--videos", src / "videos"], work, env)  # fmt: skip
    assert "split train" in build.stdout and "videos missing: 0" in build.stdout
    predict = run([v2c, "predict", "ws"], work, env)
    assert "77 clips (77 new" in predict.stdout
    export = run([v2c, "export", "ws", "--name", "v1"], work, env)
    assert "exported to" in export.stdout and (work / "ws" / "exports" / "v1" / "manifest.json").is_file()
    port = free_port()
    server = subprocess.Popen([v2c, "review", work / "ws", "--port", str(port)], cwd=work, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)  # fmt: skip
    try:
        seen = check_review(f"http://127.0.0.1:{port}", server)
    finally:
        stop(server)
    assert seen["page_bytes"] > 0 and seen["video_bytes"] > 0 and seen["clip_id"].startswith("ssv2:")

