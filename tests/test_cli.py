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


def test_the_console_script_is_not_run_again_in_its_workers(tmp_path):
    """multiprocessing runs a script's __main__ again in every process it starts; the `v2c` script's is
    marked as v2c_data.__main__'s, so its forkserver and workers import no click (nor this CLI)."""
    import subprocess
    import sys

    (tmp_path / "probe_modules.py").write_text(
        "import sys\n\n\ndef loaded():\n"
        "    return sorted(m for m in ('click', 'rich', 'v2c_data.cli') if m in sys.modules)\n"
    )
    script = tmp_path / "v2c"  # what pip writes for the console script (argv given: no quick exit)
    script.write_text(
        "import sys\n"
        f"sys.path.insert(0, {str(tmp_path)!r})\n"
        "from v2c_data.cli import main, _as_package_main\n"
        "if __name__ == '__main__':\n"
        "    _as_package_main()\n"
        "    from probe_modules import loaded\n"
        "    from v2c_data.run import map_guarded, start_forkserver\n"
        "    start_forkserver(['probe_modules'])\n"
        "    print(sys.modules['__main__'].__spec__.name, [r for _, r in map_guarded(loaded, [()], timeout_s=60)])\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.split(maxsplit=1) == ["v2c_data.__main__", "[[]]\n"], out.stderr


def test_the_console_scripts_early_server_and_resource_tracker_are_forks_of_it(tmp_path):
    """v2c_data._early starts the forkserver and multiprocessing's resource tracker as forks of the `v2c` process
    (same command line: no new interpreter), and the workers are forks of that server."""
    import subprocess
    import sys

    script = tmp_path / "v2c"
    script.write_text(
        "import os, sys\n"
        "sys.argv = ['v2c', 'keyframes', 'clips']\n"
        "from v2c_data.cli import main, _as_package_main\n"
        "_as_package_main()\n"
        "from multiprocessing import forkserver, resource_tracker\n"
        "from v2c_data.run import map_guarded\n"
        "server, tracker = forkserver._forkserver._forkserver_pid, resource_tracker._resource_tracker._pid\n"
        "line = lambda pid: open(f'/proc/{pid}/cmdline', 'rb').read()\n"
        "parents = [r for _, r in map_guarded(os.getppid, [(), ()], jobs=2)]\n"
        "print(line(server) == line(os.getpid()), line(tracker) == line(os.getpid()), parents == [server] * 2)\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.split() == ["True", "True", "True"], out.stderr


def test_the_console_scripts_workers_are_started_ahead_and_taken_by_the_first_map(tmp_path):
    """`v2c ... --jobs 3` forks its three workers from the early server before the command asks for any
    (v2c_data._early, run._prestart); map_guarded takes them (their pids do the tasks); the one left over ends
    with the process."""
    import subprocess
    import sys
    import time
    from pathlib import Path

    script = tmp_path / "v2c"
    script.write_text(
        "import os, sys\n"
        "sys.argv = ['v2c', 'keyframes', 'clips', '--jobs', '3']\n"
        "from v2c_data.cli import main, _as_package_main\n"
        "_as_package_main()\n"
        "from v2c_data import run\n"
        "with run._prestarting:\n"
        "    run._prestarting.wait_for(lambda: not run._prestart_left[0], 60)\n"
        "ahead = [w.process.pid for w in run._PRESTARTED]\n"
        "done = sorted({r for _, r in run.map_guarded(os.getpid, [(), (), (), ()], jobs=2)})\n"
        "print(len(ahead), set(done) <= set(ahead[:2]), run._PRESTARTED[0].process.pid == ahead[2])\n"
        "print(ahead[2])\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, check=True, timeout=120)
    first, left = out.stdout.splitlines()
    assert first.split() == ["3", "True", "True"], out.stderr
    for _ in range(100):  # (its server, which reaps it, ends with the process too)
        status = Path(f"/proc/{left}/status")
        if not status.exists() or "zombie" in status.read_text().lower():
            break
        time.sleep(0.1)
    else:
        raise AssertionError(f"the worker not taken, pid {left}, still runs")


def test_at_most_eight_workers_are_started_ahead(tmp_path):
    """`--jobs 20`: eight started ahead (run._PRESTART_MAX); map_guarded starts the rest itself, as before."""
    import subprocess
    import sys

    script = tmp_path / "v2c"
    script.write_text(
        "import sys\n"
        "sys.argv = ['v2c', 'keyframes', 'clips', '--jobs', '20']\n"
        "from v2c_data.cli import main\n"
        "from v2c_data import run\n"
        "with run._prestarting:\n"
        "    run._prestarting.wait_for(lambda: not run._prestart_left[0], 60)\n"
        "print(len(run._PRESTARTED))\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "8", out.stderr


@pytest.mark.parametrize("args", [["predict", "{tmp}"], ["ingest", "/nonexistent-folder", "--workspace", "{tmp}/ws"]])
def test_a_command_that_fails_before_its_workers_says_only_its_error(tmp_path, args):
    """The workers started ahead of a command that fails first (not a workspace, a usage error) end quietly:
    the user sees the command's one-line error, no worker's traceback."""
    import subprocess
    import sys
    from pathlib import Path

    v2c = str(Path(sys.executable).with_name("v2c"))
    out = subprocess.run([v2c, *(a.format(tmp=tmp_path) for a in args)], capture_output=True, text=True, timeout=120)
    assert out.returncode in (1, 2) and "Traceback" not in out.stderr and "rror" in out.stderr, out.stderr


@pytest.mark.parametrize("enabled", [True, False])
def test_the_progress_bar_thread_applies_what_came_before_it(enabled, monkeypatch):
    """run.progress_bar: rich's bar is made by a thread; tasks and updates made before it is up reach it, and
    the block's end waits for it. Disabled, it imports nothing."""
    from v2c_data.run import progress_bar

    monkeypatch.delenv("TTY_COMPATIBLE", raising=False)
    monkeypatch.setenv("FORCE_COLOR", "1")  # a terminal, as rich decides (pytest's own stdout is not one)
    with progress_bar(enabled) as bar:
        job = bar.add_task("predict x", total=3, counts="")
        bar.update(job, advance=1, counts="a")
        bar.update(job, advance=1, counts="b")
        if enabled:
            bar._thread.join()
            task = bar._progress.tasks[job]
            assert (task.description, task.total, task.completed, task.fields["counts"]) == ("predict x", 3, 2, "b")
            bar.update(job, advance=1)
            assert bar._progress.tasks[job].completed == 3
        else:
            assert bar._thread is None and bar._progress is None


def test_the_progress_bar_imports_no_rich_where_rich_would_show_nothing():
    """With standard output a pipe (no FORCE_COLOR / TTY_COMPATIBLE), rich's transient bar draws nothing and
    leaves one empty line (checked on rich itself), so run.progress_bar does not import rich: the same output."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE")}
    rich_alone = (
        "from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn\n"
        "with Progress(TextColumn('{task.description}'), BarColumn(), MofNCompleteColumn(),"
        " TextColumn('{task.fields[counts]}'), TimeElapsedColumn(), transient=True) as bar:\n"
        "    job = bar.add_task('predict x', total=2, counts='')\n"
        "    bar.update(job, advance=2, counts='done')\n"
    )
    ours = (
        "import sys\n"
        "from v2c_data.run import progress_bar\n"
        "with progress_bar() as bar:\n"
        "    job = bar.add_task('predict x', total=2, counts='')\n"
        "    bar.update(job, advance=2, counts='done')\n"
        "print('rich' in sys.modules, file=sys.stderr)\n"
    )
    rich_out = subprocess.run([sys.executable, "-c", rich_alone], capture_output=True, env=env, timeout=60, check=True)
    out = subprocess.run([sys.executable, "-c", ours], capture_output=True, env=env, timeout=60, check=True)
    assert rich_out.stdout == out.stdout == b"\n" and out.stderr.strip() == b"False", out.stderr


def test_python_dash_m_runs_the_cli():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "v2c_data", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "Usage:" in out.stdout


@pytest.mark.parametrize(("args", "started"), [
    pytest.param(["ingest", "clips", "--workspace", "ws"], True, id="ingest"),
    pytest.param(["--debug", "predict", "ws", "--detector=hands"], True, id="predict"),
    pytest.param(["predict", "ws", "--executor", "ray"], False, id="ray"),
    pytest.param(["ingest", "--help"], False, id="help"),
    pytest.param(["export", "ws", "--name", "a"], False, id="no-workers"),
])  # fmt: skip
def test_the_console_script_starts_its_workers_server_before_click(tmp_path, args, started):
    """v2c_data._early: `v2c ingest|predict|keyframes` start the forkserver before the CLI imports click."""
    import subprocess
    import sys

    script = tmp_path / "v2c"
    script.write_text(
        "import sys\n"
        f"sys.argv = ['v2c', *{args!r}]\n"
        "from multiprocessing import forkserver\n"
        "seen = {}\n"
        "class Hook:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'click' and not seen:\n"
        "            seen['server'] = getattr(forkserver._forkserver, '_forkserver_pid', None) is not None\n"
        "sys.meta_path.insert(0, Hook())\n"
        "from v2c_data.cli import main\n"
        "print(seen['server'])\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == str(started), out.stderr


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


def test_forkserver_fork_of_a_gone_caller_is_quiet(capsys):
    from v2c_data._forkserver import _quiet_orphan

    _quiet_orphan(EOFError, EOFError("Ran out of input"), None)  # its start-up data never came: nothing printed
    assert capsys.readouterr().err == ""
    try:
        raise ValueError("a real error")
    except ValueError as err:
        _quiet_orphan(ValueError, err, err.__traceback__)
    assert "ValueError: a real error" in capsys.readouterr().err
