"""The ``v2c`` command. Thin: each command parses its arguments, calls one library function, prints.

Usage mistakes exit 2 with "Try 'v2c ... --help'"; other failures exit 1 with one line naming the
input (add ``--debug`` for the traceback).
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import click

from v2c_data.errors import V2CError


@functools.cache
def _console():
    """The commands' rich console on stderr, made at its first use (most commands print without it)."""
    from rich.console import Console

    return Console(stderr=True)


EXISTING_FILE = click.Path(exists=True, dir_okay=False, path_type=Path)
EXISTING_DIR = click.Path(exists=True, file_okay=False, path_type=Path)
WORKSPACE = click.Path(file_okay=False, path_type=Path)
EXTRAS = {"torch": "models", "torchvision": "models", "transformers": "models", "tokenizers": "models",
          "PIL": "models", "ray": "ray", "fiftyone": "fiftyone", "defusedxml": "interop"}  # fmt: skip
"""Optional packages -> the extra of pyproject.toml that installs them (named when a command needs one)."""
JOBS_HELP = "Workers [local: this machine's cores, --jobs 1 for one; ray: the cluster's CPUs]."


def executor_options(fn):
    """``--executor`` and ``--ray-address`` (v2c_data.run) of the commands that run per-clip work."""
    fn = click.option("--ray-address", help="Ray cluster to run on with --executor ray (default: $RAY_ADDRESS, "
                      "else a Ray started on this machine). The workspace must be on storage every node sees.")(fn)
    return click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
                        help="local: worker processes on this machine; ray: Ray Data tasks and model actors "
                        "(pip install 'v2c-data[ray]').")(fn)  # fmt: skip


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.version_option(package_name="v2c-data")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """v2c: build, pre-annotate, review and export video -> robot-command datasets."""
    ctx.obj = {"debug": debug}


BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")
"""What OpenBLAS (numpy's) reads for its thread count when it loads; set by the user, they are left alone."""


def _one_blas_thread() -> None:
    """numpy's OpenBLAS on one thread in ``v2c predict`` on local workers (one per core) and in its workers,
    unless the user chose a count: set before numpy loads, inherited by the workers' forkserver. Their per-clip
    work makes only small matrix products, for which OpenBLAS's threads cost more than they do."""
    if not any(name in os.environ for name in BLAS_THREAD_VARIABLES):
        os.environ["OPENBLAS_NUM_THREADS"] = "1"


# ---- v2c env ---------------------------------------------------------------------------------------
@cli.command("env")
def env_command() -> None:
    """Print versions of v2c and its main dependencies (paste this into bug reports)."""
    from v2c_data.environment import describe_environment

    for key, value in describe_environment().items():
        click.echo(f"{key}: {value}")


# ---- v2c sample ------------------------------------------------------------------------------------
@cli.command("sample")
@click.argument("workspace", type=WORKSPACE)
@click.option("--seed", default=0, show_default=True, help="Random seed of the generated sample.")
def sample_command(workspace: Path, seed: int) -> None:
    """Write the bundled SSv2-format sample (JSON files and generated webm clips) into WORKSPACE/sources/ssv2/."""
    from v2c_data.sample import write_sample

    paths = write_sample(workspace, seed=seed)
    click.echo(f"sample written to {paths.root} ({paths.num_videos} videos)")


# ---- v2c ssv2 ... ----------------------------------------------------------------------------------
@cli.group("ssv2")
def ssv2_group() -> None:
    """Something-Something V2: build the ten-primitive splits from the official files."""


@ssv2_group.command("build")
@click.option("--labels", type=EXISTING_FILE, required=True, help="something-something-v2-labels.json")
@click.option("--train", type=EXISTING_FILE, required=True, help="something-something-v2-train.json")
@click.option("--validation", type=EXISTING_FILE, required=True, help="something-something-v2-validation.json")
@click.option("--test", type=EXISTING_FILE, help="something-something-v2-test.json (ids only; becomes 'unlabelled').")
@click.option("--videos", type=EXISTING_DIR, help="Folder of <id>.webm videos; missing ones are recorded per clip.")
@click.option("--templates", type=EXISTING_FILE, help="Template mapping CSV (default: the shipped strict profile).")
@click.option(
    "--profile",
    type=click.Choice(["strict", "broad"]),
    default="strict",
    show_default=True,
    help="Which column set of the shipped mapping to use (ignored with --templates).",
)
@click.option("--workspace", type=WORKSPACE, required=True, help="Workspace folder (created if missing).")
@click.option("--strict", "strict_entries", is_flag=True, help="Fail on the first bad entry instead of rejecting it.")
def ssv2_build_command(**kwargs) -> None:
    """Read the official SSv2 files and write clips.parquet, rejected.parquet and reports/build.json."""
    from v2c_data.ssv2 import build_ssv2, print_report

    report = build_ssv2(**kwargs)
    print_report(report)


# ---- v2c objects ... -------------------------------------------------------------------------------
@cli.group("objects")
def objects_group() -> None:
    """Object names: canonical category and set (standard / novel / other) of free text."""


@objects_group.command("normalize")
@click.argument("texts", nargs=-1)
@click.option("--file", "file", type=click.File("r", encoding="utf-8"), help="One text per line ('-' for stdin).")
@click.option("--json", "as_json", is_flag=True, help="One JSON object per line: text, name, set.")
def objects_normalize_command(texts: tuple[str, ...], file, as_json: bool) -> None:
    """Print the canonical name and set of each TEXT (and of each line of --file), in input order."""
    import orjson

    from v2c_data.objects import normalize

    inputs = list(texts) + ([line.rstrip("\r\n") for line in file] if file else [])
    if not inputs:
        raise click.UsageError("give TEXT arguments or --file")
    for text in inputs:
        result = normalize(text)
        if as_json:
            click.echo(orjson.dumps({"text": result.text, "name": result.name, "set": result.set}).decode())
        else:
            click.echo(f"{result.text}\t{result.name if result.name is not None else ''}\t{result.set}")


# ---- v2c export / v2c export diff -------------------------------------------------------------------
class _ExportGroup(click.Group):
    """``v2c export WS --name NAME`` runs the hidden ``write`` command; ``v2c export diff A B`` compares."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        from v2c_data.workspace import Workspace

        help_only = args[:1] in (["-h"], ["--help"])
        workspace_named_like_a_command = (
            bool(args) and "--name" in args and Workspace.at(args[0], holding=False) is not None
        )
        if not help_only and (not args or args[0] not in self.commands or workspace_named_like_a_command):
            args = ["write", *args]
        return super().parse_args(ctx, args)


@cli.group("export", cls=_ExportGroup)
def export_group() -> None:
    """Write an export, or compare two.

    \b
    v2c export WORKSPACE --name NAME [--force]   write exports/NAME/ (v2c export write --help)
    v2c export WORKSPACE --format label-studio   tasks for Label Studio (or cvat, fiftyone; docs/guides/interop.md)
    v2c export diff A B [--workspace WS]         what changed from export A to export B
    """


@export_group.command("write", hidden=True)
@click.argument("workspace", type=EXISTING_DIR)
@click.option("--name", help="Export folder name under WORKSPACE/exports/ (letters, digits, . _ -) [required for "
              "parquet; label-studio, cvat: the format's name; fiftyone: the dataset's, v2c-<workspace folder>].")
@click.option("--force", is_flag=True, help="Replace an existing export of that name.")
@click.option("--format", "format_", type=click.Choice(["parquet", "label-studio", "cvat", "fiftyone"]),
              default="parquet", show_default=True,
              help="parquet: the ground truth; label-studio, cvat: tasks with the proposals for those tools; "
                   "fiftyone: a FiftyOne dataset (docs/guides/interop.md).")
@click.option("--media-url", help="label-studio: prefix of the video URLs [/data/local-files/?d=].")
def export_command(workspace: Path, name: str | None, force: bool, format_: str, media_url: str | None) -> None:
    """Write the ground truth (train/test/test_novel/self Parquet), dataset card and manifest to exports/NAME/;
    or, with --format, the clips and proposals for Label Studio, CVAT or FiftyOne."""
    if format_ != "parquet":
        from v2c_data.interop import export_for

        click.echo(export_for(workspace, format_, name=name, force=force, media_url=media_url))
        return
    if not name:
        raise click.UsageError("--name is required for a parquet export (e.g. --name v1)")
    from v2c_data.export import export_workspace

    result = export_workspace(workspace, name, force=force)
    rows = ", ".join(f"{split} {n}" for split, n in result.rows.items())
    click.echo(f"exported to {result.path} ({rows})")


@export_group.command("diff")
@click.argument("a")
@click.argument("b")
@click.option("--workspace", type=EXISTING_DIR, help="Workspace whose exports/ A and B name (else A, B are folders).")
@click.option("--out", type=WORKSPACE, help="Folder for export_diff.json and export_diff.parquet (one row per change).")
@click.option("--limit", type=click.IntRange(0), default=30, show_default=True, help="Changed clips listed here.")
def export_diff_command(a: str, b: str, workspace: Path | None, out: Path | None, limit: int) -> None:
    """Clips added, removed and changed per split from export A to B, with who decided each change."""
    from v2c_data.export_diff import diff_exports, print_diff

    diff = diff_exports(a, b, workspace)
    print_diff(diff, limit=limit)
    if out is not None:
        paths = diff.write(out)
        click.echo(f"diff written to {paths['json']} and {paths['parquet']}")


# ---- v2c import ------------------------------------------------------------------------------------
@cli.group("import")
def import_group() -> None:
    """Bring decisions made in Label Studio or CVAT back into the review journal (docs/guides/interop.md)."""


def _reviewer_map(values: tuple[str, ...]) -> dict[str, str]:
    pairs = [value.partition("=") for value in values]
    bad = [value for value, (_, sep, name) in zip(values, pairs, strict=True) if not sep or not name.strip()]
    if bad:
        raise click.BadParameter(f"{bad[0]!r}: expected USER_ID=NAME (e.g. 1=ana)", param_hint="--reviewer")
    return {user.strip(): name.strip() for user, _, name in pairs}


@import_group.command("label-studio")
@click.argument("workspace", type=EXISTING_DIR)
@click.argument("export_file", type=EXISTING_FILE)
@click.option("--reviewer", "reviewers", multiple=True, metavar="USER_ID=NAME",
              help="Reviewer name of a Label Studio user id (repeatable) [the exported email, else label-studio:ID].")
@click.option("--confirm-new", is_flag=True, help="Keep object names outside annotations/objects.yaml as new names.")
def import_label_studio_command(workspace: Path, export_file: Path, reviewers: tuple[str, ...],
                                confirm_new: bool) -> None:
    """Store the annotations of a Label Studio JSON export (EXPORT_FILE) as review decisions: all or none."""
    from v2c_data.interop.label_studio import import_label_studio

    report = import_label_studio(workspace, export_file, reviewers=_reviewer_map(reviewers), confirm_new=confirm_new)
    click.echo(report.summary())


@import_group.command("cvat")
@click.argument("workspace", type=EXISTING_DIR)
@click.argument("files", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--reviewer", help="Who reviewed in CVAT [the task's assignee, else its owner].")
@click.option("--confirm-new", is_flag=True, help="Keep object names outside annotations/objects.yaml as new names.")
def import_cvat_command(workspace: Path, files: tuple[Path, ...], reviewer: str | None, confirm_new: bool) -> None:
    """Store the decisions of CVAT exports (FILES: "CVAT for video 1.1" XML, or folders of them): all or none."""
    from v2c_data.interop.cvat import import_cvat

    report = import_cvat(workspace, list(files), reviewer=reviewer, confirm_new=confirm_new)
    click.echo(report.summary())


# ---- v2c agreement ---------------------------------------------------------------------------------
@cli.command("agreement")
@click.argument("workspace", type=EXISTING_DIR)
@click.option("--out", type=WORKSPACE, help="Report folder [WORKSPACE/reports].")
@click.option("--seed", default=0, show_default=True, help="Seed of the bootstrap intervals.")
def agreement_command(workspace: Path, out: Path | None, seed: int) -> None:
    """Reviewer agreement (kappa with 95% bootstrap CI, exact match, objects, targets) and per-reviewer stats.

    Writes agreement.json, agreement.md, agreement_confusion.csv and .png.
    """
    from v2c_data.review.agreement import summary_lines, write_agreement

    with _console().status("reading the journal and computing agreement"):
        report = write_agreement(workspace, out, seed=seed)
    for line in summary_lines(report.result):
        click.echo(line)
    click.echo(f"report written to {report.paths['md']} (and .json, _confusion.csv, _confusion.png)")


# ---- v2c train / v2c test-action -------------------------------------------------------------------
@cli.command("train")
@click.argument("export_dir", type=EXISTING_DIR)
@click.option("--out", "run_dir", type=WORKSPACE, required=True, help="Run folder (last.pt, train.json); resumes.")
@click.option("--epochs", type=click.IntRange(1), help="Epochs in all [50].")
@click.option("--batch-size", type=click.IntRange(1), help="Clips per step [64].")
@click.option("--lr", type=click.FloatRange(0, min_open=True), help="Initial learning rate, cosine-annealed [0.01].")
@click.option("--momentum", type=click.FloatRange(0, 1), help="SGD momentum [0.9].")
@click.option("--weight-decay", type=click.FloatRange(0), help="SGD weight decay [5e-4].")
@click.option("--clip-grad", type=click.FloatRange(0, min_open=True), help="Max gradient L2 norm [20].")
@click.option("--dropout", type=click.FloatRange(0, 1, max_open=True), help="Dropout before the head [0.5].")
@click.option("--segments", "num_segments", type=click.IntRange(1), help="Frames sampled per clip [8].")
@click.option("--crop-size", type=click.IntRange(32), help="Input side in pixels [224].")
@click.option("--workers", type=click.IntRange(0), help="DataLoader worker processes decoding video [4].")
@click.option("--seed", type=int, help="Random seed [0].")
@click.option("--no-amp", "amp", flag_value=False, default=None, help="Disable mixed precision on CUDA.")
@click.option("--device", help="auto | cpu | cuda | cuda:N [auto].")
@click.option("--pretrained", type=EXISTING_FILE, help="torchvision resnet50 ImageNet state dict (never downloaded).")
@click.option("--video-root", type=EXISTING_DIR, help="Folder that relative video_path values start from.")
def train_command(export_dir: Path, run_dir: Path, pretrained: Path | None, video_root: Path | None, **options) -> None:
    """Train the TSM ResNet-50 action model on EXPORT_DIR/train.parquet (the paper's recipe by default)."""
    from v2c_data.action.train import TrainConfig, train_action

    config = TrainConfig(**{key: value for key, value in options.items() if value is not None})
    report = train_action(export_dir, run_dir, config, pretrained=pretrained, video_root=video_root, console=_console())
    click.echo(f"trained {report.epochs_done}/{config.epochs} epochs; checkpoint {report.checkpoint}"
               f" ({report.num_bad_clips} unreadable clips skipped)")


@cli.command("test-action")
@click.argument("checkpoint", type=EXISTING_FILE)
@click.argument("export_dir", type=EXISTING_DIR)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path),
              help="Predictions Parquet [CHECKPOINT_DIR/action_predictions.parquet]; metrics go beside it (.json).")
@click.option("--split", "splits", multiple=True,
              type=click.Choice(["train", "test", "test_novel", "self", "unlabelled"]),
              help="Splits to test (repeatable) [test, test_novel, self (+ unlabelled for a workspace) present].")
@click.option("--crops", "num_crops", type=click.Choice(["1", "3"]), default="3", show_default=True,
              help="Centre crop, or left/centre/right at full height.")
@click.option("--clips", "num_clips", type=click.Choice(["1", "2"]), default="1", show_default=True,
              help="Segment centres, or centres and starts.")
@click.option("--batch-size", type=click.IntRange(1), default=8, show_default=True)
@click.option("--workers", type=click.IntRange(0), default=4, show_default=True,
              help="Decoding workers (DataLoader processes; Ray tasks with --executor ray, 0: the cluster's CPUs).")
@click.option("--segments", "num_segments", type=click.IntRange(1), help="Override the checkpoint's (reference: 8).")
@click.option("--crop-size", type=click.IntRange(32), help="Override the checkpoint's input side.")
@click.option("--device", default="auto", show_default=True)
@click.option("--video-root", type=EXISTING_DIR, help="Folder that relative video_path values start from.")
@executor_options
def test_action_command(checkpoint: Path, export_dir: Path, splits: tuple[str, ...], num_crops: str,
                        num_clips: str, **options) -> None:
    """Test a TSM checkpoint on EXPORT_DIR: top-1 / top-5 per split and a top-5 predictions Parquet.

    EXPORT_DIR may also be a workspace: its clips (unlabelled ones too) are predicted for `v2c predict --action`.
    """
    from v2c_data.action.test import run_action_test

    report = run_action_test(checkpoint, export_dir, splits=splits or None, num_crops=int(num_crops),
                             num_clips=int(num_clips), console=_console(), **options)
    for split, m in report.metrics.items():
        top1 = "-" if m["top1"] is None else f"{m['top1']:.3f}"  # fractions, as `v2c evaluate` prints them
        top5 = "-" if m["top5"] is None else f"{m['top5']:.3f}"
        click.echo(f"{split}: top-1 {top1}  top-5 {top5}  (n={m['n']}, skipped {m['skipped']})")
    click.echo(f"predictions written to {report.predictions_path}")


# ---- v2c evaluate ----------------------------------------------------------------------------------
@cli.command("evaluate")
@click.option("--predictions", "-p", "predictions", multiple=True, required=True,
              help="Predictions file, PATH or NAME=PATH (repeat for several runs): WS/predictions/RUN.parquet, "
                   "v2c test-action output, or Parquet/JSONL/CSV with clip_id and command / action_topk.")
@click.option("--ground-truth", "-g", type=click.Path(exists=True, path_type=Path), required=True,
              help="Export folder (WS/exports/NAME) or a Parquet/JSONL/CSV with clip_id and command.")
@click.option("--splits", help="Comma-separated export splits to evaluate [test,test_novel,self].")
@click.option("--by", type=click.Choice(["object_set", "split", "none"]), default="object_set", show_default=True,
              help="Sets reported besides 'overall'.")
@click.option("--baseline", help="Run NAME the relative gains are computed against.")
@click.option("--tokenizer", type=click.Choice(["auto", "ptb", "python"]), default="auto", show_default=True,
              help="PTB jar (needs Java) or the Python PTB-equivalent; auto: PTB when Java is present.")
@click.option("--no-meteor", "meteor", flag_value=False, default=True, help="Skip METEOR (and its JVM start).")
@click.option("--out", type=WORKSPACE, help="Folder for report.md, report.json, report.csv, confusion matrices.")
def evaluate_command(predictions: tuple[str, ...], ground_truth: Path, splits: str | None, by: str,
                     baseline: str | None, tokenizer: str, meteor: bool, out: Path | None) -> None:
    """Score predictions against ground truth: BLEU-1..4, ROUGE-L, METEOR, CIDEr; top-1/top-5 of actions."""
    from v2c_data.evaluate import evaluate

    split_names = [s.strip() for s in splits.split(",") if s.strip()] if splits else None
    with _console().status("scoring (pycocoevalcap; METEOR's JVM takes a few seconds to start)"):
        report = evaluate(list(predictions), ground_truth, splits=split_names, by=by, baseline=baseline,
                          out=out, tokenizer=tokenizer, meteor=meteor)
    click.echo(report.to_frame().to_string(index=False, float_format=lambda v: f"{v:.3f}", na_rep="-"))
    for note in report.notes + [f"{run.name}: {note}" for run in report.runs for note in run.notes]:
        _console().print(f"[yellow]note:[/yellow] {note}", markup=True, highlight=False)
    if out is not None:
        click.echo(f"report written to {out}/report.md, report.json, report.csv")


# ---- v2c review ------------------------------------------------------------------------------------
@cli.command("review")
@click.argument("workspace", type=EXISTING_DIR)
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on (0.0.0.0: every network).")
@click.option("--port", default=7860, show_default=True, type=click.IntRange(1, 65535), help="Port to listen on.")
@click.option("--auth", "auth_file", type=EXISTING_FILE,
              help='users.json: {"name": "password" | "sha256:<hex>"} or {"name": {"password": ..., "roles": '
                   '["adjudicator"]}}; every page and API call then needs a login.')
@click.option("--run", type=EXISTING_FILE, help="Predictions file to review (default: the newest in predictions/).")
@click.option("--reviewer", help="Your name on every decision (without --auth; else the page asks and keeps it).")
@click.option("--double-review", "double_review", type=click.FloatRange(0, 1), default=None,
              help="Share of clips (0.1 = one in ten, by clip id, per split and primitive) queued blind to a second "
                   "reviewer: the 'second_review' status filter. Default: workspace.json's review.double_review, "
                   "else 0.")
@click.option("--adjudicator", is_flag=True,
              help="Without --auth: this page's reviewer may record adjudicated (final) decisions (key A). With --auth "
                   'give users the role instead: {"ana": {"password": "...", "roles": ["adjudicator"]}}.')
@click.option("--learn-every", "learn_every", type=click.IntRange(1), default=None,
              help="The closed loop: retrain (`v2c learn`, in the background) after every N new decisions; the queue "
                   "re-ranks on the new model when it finishes.")
def review_command(workspace: Path, host: str, port: int, auth_file: Path | None, run: Path | None,
                   reviewer: str | None, double_review: float | None, adjudicator: bool,
                   learn_every: int | None) -> None:  # fmt: skip
    """Open WORKSPACE in the review UI (Gradio) at http://HOST:PORT (keys: see the page's / drawer)."""
    from v2c_data.review.app import launch

    if reviewer is not None and auth_file is not None:
        raise click.UsageError("give --reviewer or --auth, not both (with --auth the login is the reviewer)")
    if adjudicator and auth_file is not None:
        raise click.UsageError('with --auth, give adjudicators the role in the users file ("roles": ["adjudicator"]), '
                               "not --adjudicator")  # fmt: skip
    launch(workspace, host=host, port=port, auth_file=auth_file, run=run, reviewer=reviewer, adjudicator=adjudicator,
           double_review=double_review, learn_every=learn_every)  # fmt: skip


# ---- v2c predict -----------------------------------------------------------------------------------
@cli.command("predict")
@click.argument("workspace", type=EXISTING_DIR)
@click.option("--run", default="default", show_default=True, help="Run name: writes predictions/RUN.parquet.")
@click.option("--detector", default="auto", show_default=True,
              help="auto (hands+oid on self-recorded clips, motion on SSv2 clips) | hands+oid[:stride=6,model=full|"
                   "lite,min_score=0.03] (MediaPipe hands + the Open Images SSD; weights: make weights) | "
                   "motion | hands[:stride=3,model=full|lite,min_conf=0.3,objects=grabcut|none] (MediaPipe, offline) | "
                   "something-else:PATH | hand-object:WEIGHTS | zero-shot:MODEL[,hand_threshold=0.3,"
                   "object_threshold=0.25,objects=vocabulary|generic] (Grounding DINO, OWLv2: a hub id or folder) | "
                   "hands+zero-shot:MODEL[,...]")
@click.option("--vlm", help="VLM naming the crops: a local folder or hub id (e.g. llava-hf/llava-1.5-7b-hf).")
@click.option("--namer", help="Instead of --vlm: imagenet (EfficientNet-Lite0, offline; the default where it is "
              "installed), clip:MODEL (closed-vocabulary ablation), vlm:MODEL, learned (the newest `v2c learn` namer) "
              "or none.")
@click.option("--action", type=EXISTING_FILE, help="TSM checkpoint (`v2c train`; scored over the workspace first) "
              "or action predictions Parquet (`v2c test-action`); default: the clip's label primitive.")
@click.option("--no-keyframes", is_flag=True, help="Ablation: uniform frames instead of keyframes.")
@click.option("--no-selection", is_flag=True, help="Ablation: name every detected object, no role/quality selection.")
@click.option("--sparse-tracking", is_flag=True,
              help="Detect and track on the keyframes only (the paper's wording; cheaper, loses fast objects).")
@click.option("--tau", type=float, help="Keyframe threshold on the mean grey change per frame (default 0.75).")
@click.option("--top-m", type=click.IntRange(1), help="Keyframes (or uniform frames) per clip (default 8).")
@click.option("--working-size", type=click.IntRange(16), default=240, show_default=True,
              help="Short side in px of the frames keyframes, detection and tracking see (never enlarged; 240-360 "
                   "is sensible). Crops are cut from the source frames; boxes are stored in source pixels.")
@click.option("--alpha", type=float, default=1.0, show_default=True, help="Weight of crop sharpness B(o).")
@click.option("--beta", type=float, default=1.0, show_default=True, help="Weight of hand overlap IoU(o, h).")
@click.option("--clip", "clip_ids", multiple=True, help="Only this clip id (repeatable).")
@click.option("--jobs", type=click.IntRange(1), help=JOBS_HELP)
@executor_options
@click.option("--batch-size", type=click.IntRange(1), default=8, show_default=True,
              help="Clips per namer call (per model actor batch on Ray).")
@click.option("--timeout", "timeout_s", type=click.FloatRange(min=0, min_open=True), default=300.0,
              show_default=True, help="Seconds one clip may take before its worker is killed (the clip: failed).")
def predict_command(workspace: Path, vlm: str | None, namer: str | None, no_keyframes: bool, no_selection: bool,
                    sparse_tracking: bool,
                    tau: float | None, top_m: int | None, alpha: float, beta: float, clip_ids: tuple[str, ...],
                    action: Path | None, **options) -> None:  # fmt: skip
    """Pre-annotate WORKSPACE's clips: keyframes, hands and objects, tracks, selection, names, command."""
    if options["executor"] == "local":
        _one_blas_thread()  # 13% less CPU on the 13 real clips (docs/benchmarks/realistic.md)
    from v2c_data.pipeline.predict import PredictSettings, predict
    from v2c_data.pipeline.select import SelectionParams

    if vlm and namer:
        raise click.UsageError("give --vlm or --namer, not both")
    if not vlm and not namer:  # the offline ImageNet namer where its weights are installed
        from v2c_data.pipeline.vlm import default_namer

        namer, missing = default_namer()
        if missing:
            click.echo(f"note: {missing}")
    defaults = PredictSettings()
    settings = PredictSettings(
        namer=vlm or namer, action=str(action) if action else None, keyframes=not no_keyframes,
        selection=not no_selection, dense_tracking=not sparse_tracking,
        tau=defaults.tau if tau is None else tau, top_m=top_m or defaults.top_m,
        selection_params=SelectionParams(alpha=alpha, beta=beta), **options,
    )  # fmt: skip
    report = predict(workspace, settings, clip_ids=list(clip_ids) or None)
    click.echo(f"{report['path']}: {report['clips']} clips ({report['new']} new, {report['skipped']} already done)")
    click.echo("status: " + ", ".join(f"{k} {v}" for k, v in report["statuses"].items()))
    if report["reasons"]:
        click.echo("reasons: " + ", ".join(f"{k} {v}" for k, v in report["reasons"].items()))
    for hint in _predict_hints(report["reasons"], settings.detector):
        click.echo(f"hint: {hint}")


def _predict_hints(reasons: dict[str, int], detector: str) -> list[str]:
    """What a user can do about the reasons a run left, in the options' words (printed after its counts)."""
    hints = []
    if reasons.get("no_namer"):
        hints.append(f"{_clips(reasons['no_namer'])} commands without object names because no namer was given: "
                     "name the crops with --namer imagenet (offline, pip install -e '.[imagenet]'), --vlm MODEL or "
                     "--namer clip:MODEL, or review some clips (`v2c review`) and run `v2c learn` to train a namer "
                     "on them")  # fmt: skip
    if reasons.get("unnamed"):
        hints.append(f"{_clips(reasons['unnamed'])} an object the namer calls unknown (no name it is sure of): "
                     "name them in review (`v2c review`), and `v2c learn` learns the names from the reviewed clips")
    if reasons.get("detector_error") and detector.partition(":")[0] in ("auto", "hands+oid"):
        from v2c_data.models.weights import WEIGHTS, has_weights

        if not has_weights("oid-ssd"):
            hints.append(f"{_clips(reasons['detector_error'])} no boxes because the real-footage detector's weights "
                         f"are missing: run `{WEIGHTS['oid-ssd'].make_target}` (or give --detector motion)")
    if reasons.get("too_many_objects") and detector in ("motion", "auto"):
        hints.append(f"{_clips(reasons['too_many_objects'])} more than two moving regions at a hand: the default "
                     "motion detector expects a fixed camera and a plain table; on hand-held or cluttered footage "
                     "try --detector hands+oid")  # fmt: skip
    return hints


def _clips(count: int) -> str:
    """``1 clip has`` / ``56 clips have``: the count as a hint's subject."""
    return f"{count} clip has" if count == 1 else f"{count} clips have"


# ---- v2c learn -------------------------------------------------------------------------------------
@cli.command("learn")
@click.argument("workspace", type=EXISTING_DIR)
@click.option("--run", default="learned", show_default=True, help="Run name: writes predictions/RUN.parquet and "
              "RUN.json (the model card), models in learn/RUN/.")
@click.option("--base", help="Run whose crops and tracks to learn from (default: the newest run not written by learn).")
@click.option("--embedder", help="Image embedding: efficientnet-lite0 (the ImageNet namer's features; the default "
              "where installed), mobilenetv2[:PATH] (ImageNet; the default otherwise), torchvision:ARCH:PATH, "
              "hf:MODEL_OR_FOLDER (local only).")
@click.option("--action-model", type=click.Choice(["head", "tsm", "label"]), default="head", show_default=True,
              help="head: class-balanced logistic head on frozen features (CPU, seconds); tsm: fine-tune the TSM "
              "(GPU / Ray); label: copy the label primitive.")
@click.option("--action-prior/--no-action-prior", default=True, show_default=True,
              help="With --action-model head: multiply in what the object's path says (lift, slide, fall, tilt).")
@click.option("--seed", default=0, show_default=True, help="Seed of the cross-validation folds and the solver.")
@click.option("--device", help="torch device (default: cuda when present, else cpu).")
@click.option("--tsm-epochs", type=click.IntRange(1), default=10, show_default=True, help="With --action-model tsm.")
@click.option("--pretrained", type=EXISTING_FILE, help="With --action-model tsm: a torchvision resnet50 state dict.")
@executor_options
def learn_command(workspace: Path, run: str, base: str | None, embedder: str | None, action_model: str,
                  action_prior: bool, seed: int, device: str | None, tsm_epochs: int, pretrained: Path | None,
                  executor: str, ray_address: str | None) -> None:  # fmt: skip
    """Train the namer and the action model on WORKSPACE's reviewed clips and predict every clip (a run)."""
    from v2c_data.learn import LearnSettings, learn, summary_lines

    card = learn(workspace, LearnSettings(run=run, base=base, embedder=embedder, action_model=action_model,
                                          action_prior=action_prior, seed=seed, device=device, tsm_epochs=tsm_epochs,
                                          tsm_pretrained=str(pretrained) if pretrained else None, executor=executor,
                                          ray_address=ray_address))  # fmt: skip
    for line in summary_lines(card):
        click.echo(line)


# ---- v2c ingest / v2c keyframes --------------------------------------------------------------------
def _media_height(value: str) -> int | None:
    if value.strip().lower() == "source":
        return None
    if not value.strip().isdigit() or int(value) < 2:
        raise click.BadParameter(f"expected a height in pixels (>= 2) or 'source', got {value!r}")
    return int(value)


@cli.command("ingest")
@click.argument("directory", type=EXISTING_DIR)
@click.option("--workspace", type=WORKSPACE, required=True, help="Workspace folder (created if missing).")
@click.option("--labels", type=EXISTING_FILE, help="CSV or JSON sidecar: file name -> command (or action/object/...).")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=12.0, show_default=True,
              help="Frame rate of keyframe scoring and of transcoded copies (never above the source's).")
@click.option("--height", default="240", show_default=True, callback=lambda ctx, param, value: _media_height(value),
              help="Height in pixels of transcoded copies (HEVC, MPEG-4, MJPEG, ...; width keeps the aspect), or "
                   "'source' to keep the source height. Browser-playable files (H.264, VP8, VP9, AV1) are kept "
                   "or remuxed at their own size, never re-encoded.")  # fmt: skip
@click.option("--tau", type=float, help="Keyframe threshold on the mean grey change per frame (default 0.75).")
@click.option("--top-m", type=click.IntRange(1), help="At most this many keyframes per clip (default 8).")
@click.option("--jobs", type=click.IntRange(1), help=JOBS_HELP)
@executor_options
@click.option("--timeout", "timeout_s", type=click.FloatRange(min=0, min_open=True), default=300.0,
              show_default=True, help="Seconds one file may take to decode before it is killed and rejected.")
def ingest_command(tau: float | None, top_m: int | None, **kwargs) -> None:  # fmt: skip
    """Ingest the self-recorded videos under DIRECTORY: probe, hash, playable copy, keyframes, clip rows."""
    from v2c_data.ingest import ingest_recorded, print_report
    from v2c_data.pipeline.keyframes import DEFAULT_TAU, DEFAULT_TOP_M

    report = ingest_recorded(tau=DEFAULT_TAU if tau is None else tau, top_m=top_m or DEFAULT_TOP_M, **kwargs)
    print_report(report)


@cli.command("keyframes")
@click.argument("workspace", type=EXISTING_DIR)
@click.option("--tau", type=float, help="Keyframe threshold on the mean grey change per frame (default 0.75).")
@click.option("--top-m", type=click.IntRange(1), help="At most this many keyframes per clip (default 8).")
@click.option("--jobs", type=click.IntRange(1), help=JOBS_HELP)
@executor_options
@click.option("--force", is_flag=True, help="Recompute clips that already have keyframes.")
@click.option("--timeout", "timeout_s", type=click.FloatRange(min=0, min_open=True), default=300.0,
              show_default=True, help="Seconds one video may take to decode before it is killed.")
def keyframes_command(workspace: Path, tau: float | None, top_m: int | None, **kwargs) -> None:  # fmt: skip
    """Fill keyframes (frame indices + JPEGs in media/) for every clip of WORKSPACE with a readable video."""
    from v2c_data.pipeline.keyframes import DEFAULT_TAU, DEFAULT_TOP_M, fill_keyframes

    report = fill_keyframes(workspace, tau=DEFAULT_TAU if tau is None else tau, top_m=top_m or DEFAULT_TOP_M,
                            **kwargs)  # fmt: skip
    click.echo(f"{report['clips_with_video']} clips with a video: {report['done']} done, {report['skipped']} "
               f"skipped (have keyframes), {report['missing']} video missing, {report['failed']} failed")  # fmt: skip
    for failure in report["failures"]:
        click.echo(f"  {failure['clip_id']}: {failure['reason']} ({failure['detail']})")


# ---- v2c doctor ------------------------------------------------------------------------------------
@cli.command("doctor")
@click.argument("workspace", type=EXISTING_DIR)
@click.option("--fix-paths", is_flag=True,
              help="Rewrite video paths by the current rule (relative to the workspace when inside it, else "
                   "absolute), finding old ones relative to the current folder (run it where the build ran).")
def doctor_command(workspace: Path, fix_paths: bool) -> None:
    """Check WORKSPACE: how its clips' video paths resolve (and, with --fix-paths, repair old ones)."""
    from v2c_data.workspace import Workspace

    ws = Workspace.open(workspace)
    if fix_paths:
        fixed = ws.fix_paths()
        click.echo(f"{ws.clips_path}: {fixed['rewritten']} video paths rewritten, {fixed['unchanged']} already "
                   f"right, {fixed['missing']} not found anywhere, {fixed['no_video']} clips without a video")
    check = ws.check_paths()
    click.echo(f"{ws.root}: {check['clips']} clips; video paths {check['rule']} ({check['relative']} relative, "
               f"{check['absolute']} absolute): {check['found']} found, {check['missing']} missing, "
               f"{check['no_video']} without a video")  # fmt: skip
    if check["missing"]:
        click.echo("missing, e.g.: " + ", ".join(check["examples"]))
        if ws.legacy_paths:
            click.echo(f"this workspace was written by an older v2c; run `v2c doctor {workspace} --fix-paths` from "
                       "the folder the build ran in, or rebuild it")  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``v2c`` console script."""
    debug = "--debug" in (argv if argv is not None else sys.argv[1:])
    try:
        cli.main(args=argv, prog_name="v2c", standalone_mode=False)
    except click.exceptions.Abort:
        _console().print("aborted")
        sys.exit(130)
    except click.ClickException as err:
        err.show()
        sys.exit(err.exit_code)
    except ModuleNotFoundError as err:
        if debug or err.name is None or err.name.split(".")[0] not in EXTRAS:
            raise
        package = err.name.split(".")[0]
        command = next((a for a in (argv if argv is not None else sys.argv[1:]) if not a.startswith("-")), "")
        click.echo(f"error: `v2c {command}` needs {package}, which the core install leaves out; install the "
                   f"extra: pip install 'v2c-data[{EXTRAS[package]}]' (or `make test`, which installs it)",
                   err=True)  # fmt: skip
        sys.exit(1)
    except (V2CError, OSError) as err:
        if debug:
            raise
        click.echo(f"error: {err}", err=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
