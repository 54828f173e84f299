import json

import pytest
from click.testing import CliRunner

from v2c_data.cli import cli, main
from v2c_data.sample import write_sample


def test_sample_then_build_prints_the_report(tmp_path):
    runner = CliRunner()
    ws = tmp_path / "ws"
    paths = write_sample(ws, num_train=6, num_validation=3, num_test=2)
    result = runner.invoke(cli, ["ssv2", "build", "--labels", str(paths.labels), "--train", str(paths.train),
                                 "--validation", str(paths.validation), "--test", str(paths.test),
                                 "--videos", str(paths.videos), "--workspace", str(ws)])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "SSv2 build: 11 input entries" in result.output and "118,562" in result.output
    assert json.loads((ws / "reports" / "build.json").read_text())["input_entries"] == 11


def test_unknown_flag_is_a_usage_error():
    result = CliRunner().invoke(cli, ["ssv2", "build", "--bogus"], prog_name="v2c")
    assert result.exit_code == 2
    assert "Try 'v2c ssv2 build --help'" in result.output


def test_bad_input_exits_1_with_one_line(tmp_path, capsys):
    bad = tmp_path / "labels.json"
    bad.write_text("{not json")
    args = ["ssv2", "build", "--labels", str(bad), "--train", str(bad), "--validation", str(bad),
            "--workspace", str(tmp_path / "ws")]  # fmt: skip
    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "labels.json: not valid JSON" in err
    assert not (tmp_path / "ws").exists()  # nothing was written for a build that could not start


def test_env_lists_versions():
    result = CliRunner().invoke(cli, ["env"])
    assert result.exit_code == 0 and "pyarrow:" in result.output


def test_a_second_process_writing_the_workspace_gets_a_lock_error(tmp_path):
    import subprocess
    import sys

    from v2c_data.workspace import Workspace

    paths = write_sample(tmp_path / "ws", num_train=2, num_validation=1, num_test=0)
    args = [sys.executable, "-m", "v2c_data.cli", "ssv2", "build", "--labels", str(paths.labels),
            "--train", str(paths.train), "--validation", str(paths.validation), "--workspace", str(tmp_path / "ws")]
    with Workspace.create(tmp_path / "ws").lock():
        blocked = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert blocked.returncode == 1
    assert "another v2c process is writing this workspace" in blocked.stderr
    assert not (tmp_path / "ws" / "clips.parquet").exists()
    assert subprocess.run(args, capture_output=True, text=True, timeout=120).returncode == 0


def test_the_console_scripts_workers_import_no_cli(tmp_path):
    """multiprocessing runs a script's __main__ again in the processes it starts (as __mp_main__): the `v2c`
    script pip writes imports only v2c_data._entry at its top, so its forkserver and workers import no click,
    no rich and not the CLI."""
    import subprocess
    import sys

    (tmp_path / "probe_modules.py").write_text(
        "import sys\n\n\ndef loaded():\n"
        "    return sorted(m for m in ('click', 'rich', 'v2c_data.cli') if m in sys.modules)\n"
    )
    script = tmp_path / "v2c"  # what pip writes for the console script, its main replaced by the probe
    script.write_text(
        "import sys\n"
        f"sys.path.insert(0, {str(tmp_path)!r})\n"
        "from v2c_data._entry import main\n"
        "if __name__ == '__main__':\n"
        "    from probe_modules import loaded\n"
        "    from v2c_data.run import map_guarded, preload_worker_modules\n"
        "    preload_worker_modules(['probe_modules'])\n"
        "    print([r for _, r in map_guarded(loaded, [()], timeout_s=60)])\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout == "[[]]\n", out.stderr


@pytest.mark.parametrize("args", [["predict", "{tmp}"], ["ingest", "/nonexistent-folder", "--workspace", "{tmp}/ws"]])
def test_a_command_that_fails_before_its_workers_says_only_its_error(tmp_path, args):
    """A command that fails before its workers (not a workspace, a usage error) says its one-line error, no
    traceback."""
    import subprocess
    import sys
    from pathlib import Path

    v2c = str(Path(sys.executable).with_name("v2c"))
    out = subprocess.run([v2c, *(a.format(tmp=tmp_path) for a in args)], capture_output=True, text=True, timeout=120)
    assert out.returncode in (1, 2) and "Traceback" not in out.stderr and "rror" in out.stderr, out.stderr


def test_python_dash_m_runs_the_cli():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "v2c_data", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "Usage:" in out.stdout


def test_predict_hints_name_what_to_do():
    from v2c_data.cli import _predict_hints

    hints = _predict_hints({"no_namer": 56, "no_detections": 20, "too_many_objects": 1}, "motion")
    assert len(hints) == 2 and hints[0].startswith("56 clips have commands")
    assert "--vlm MODEL" in hints[0] and "v2c learn" in hints[0]
    assert hints[1].startswith("1 clip has more than two") and "--detector hands" in hints[1]
    assert _predict_hints({"too_many_objects": 3}, "hands") == []  # already the hand model: no advice to switch
    unnamed = _predict_hints({"unnamed": 2}, "hands")  # issue 31: the namer's unknown is explained, not left bare
    assert len(unnamed) == 1 and unnamed[0].startswith("2 clips have an object the namer calls unknown")
    assert _predict_hints({}, "motion") == []


def test_ctrl_c_while_the_command_imports_ends_as_aborted():
    """Ctrl+C in a command's first moments (cli and click still importing) ends as it does later: "aborted",
    exit 130, no traceback. The interrupt is raised by an import hook when click is imported."""
    import subprocess
    import sys

    script = """
import sys
class Interrupt:
    def find_spec(self, name, path=None, target=None):
        if name == "click":
            raise KeyboardInterrupt
sys.meta_path.insert(0, Interrupt())
sys.argv = ["v2c", "--help"]
from v2c_data._entry import main
main()
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 130, done
    assert done.stdout.strip() == "aborted" and "Traceback" not in done.stderr, done




def test_predict_runs_numpys_blas_on_one_thread_unless_the_user_chose_a_count(monkeypatch):
    """Issue 33: `v2c predict` on local workers loads OpenBLAS with one thread (13% less CPU on real clips);
    a count the user set (OPENBLAS_NUM_THREADS, OMP_NUM_THREADS, ...) is left alone."""
    import os

    from v2c_data.cli import _one_blas_thread

    monkeypatch.setattr(os, "environ", {"HOME": "/home/x"})
    _one_blas_thread()
    assert os.environ == {"HOME": "/home/x", "OPENBLAS_NUM_THREADS": "1"}
    monkeypatch.setattr(os, "environ", {"OMP_NUM_THREADS": "4"})
    _one_blas_thread()
    assert os.environ == {"OMP_NUM_THREADS": "4"}
