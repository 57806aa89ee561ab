"""The ``swimgait`` command line.

::

    swimgait run studies/quickstart.yaml            # run (or continue) a study; writes table + figures
    swimgait run --resume results/quickstart        # continue the study of a results directory
    swimgait run studies/beyond_table1.yaml --reuse results/table1   # take over units already computed
    swimgait validate studies/table1.yaml           # check a study; print it resolved, with its units
    swimgait status results/quickstart              # which units are finished
    swimgait table results/quickstart               # Table I (Markdown + CSV under RESULTS/report)
    swimgait plot results/quickstart                # learning curves and state trajectories
    swimgait merge runs/t1-seed4 runs/t1-seed5 -o results/table1   # slices (seeds, tasks, setups)
    swimgait render results/quickstart --task 1 --setup REAL-RAND/RAND --iteration 5
    swimgait robot-server --robot real --listen 127.0.0.1:50051 --new-token   # a robot for remote studies
    swimgait collect --robot parametric --episodes 12 -o logs/   # episode logs, as recorded on a robot
    swimgait calibrate logs/ --config calibrations/six.yaml -o runs/cal   # fit the source to the logs

Precedence: built-in defaults < the study YAML < flags (``--output``, ``--executor``, ``--workers``,
``--address``, and ``--set key.path=value`` for any field, e.g. ``--set learning.target_iterations=3``).

Bad input exits with status 2 and a message naming the file, line and field; a study whose units failed
exits with status 1.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    name="swimgait",
    help="Sim-to-real transfer studies of learned swimming gaits (Meger et al., ICRA 2015).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain click help: typer's rich help shows every flag as taking a <bool>
)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"swimgait {version('swimgait')}")
        except PackageNotFoundError:
            typer.echo("swimgait (not installed)")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    """Sim-to-real transfer studies of learned swimming gaits."""


def _fail(exc: Exception, code: int = 2) -> typer.Exit:
    typer.echo(f"error: {exc}", err=True)
    return typer.Exit(code)


@contextmanager
def _reported_errors(resumable: bool = False) -> Iterator[None]:
    """Turn the project's errors into an ``error: ...`` line and an exit code (2: bad input, 1: a failure
    while running); with ``resumable``, Ctrl-C says that the same command resumes (exit 130)."""
    from sim.errors import ConfigError, SwimgaitError

    try:
        yield
    except ConfigError as exc:
        raise _fail(exc, 2) from None
    except SwimgaitError as exc:
        raise _fail(exc, 1) from None
    except KeyboardInterrupt:
        if not resumable:
            raise
        typer.echo("interrupted; run the same command again to resume", err=True)
        raise typer.Exit(130) from None


def _overrides(sets: list[str] | None) -> dict:
    from transfer.study import parse_override

    return dict(parse_override(s) for s in (sets or []))


@app.command()
def run(
    study_file: Annotated[
        Path, typer.Argument(help="Study YAML, or with --resume a results directory.", show_default=False)
    ],
    output: Annotated[Path | None, typer.Option("--output", "-o", help="Results directory.")] = None,
    executor: Annotated[
        str | None, typer.Option("--executor", "-e", help="process (default), ray or serial.")
    ] = None,
    workers: Annotated[int | None, typer.Option("--workers", "-w", help="Units run at once.")] = None,
    address: Annotated[str | None, typer.Option("--address", help="Ray cluster address.")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", "-s", help="Override a field: key.path=value (YAML value).")
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="STUDY_FILE is a results directory: continue its study.")
    ] = False,
    report: Annotated[bool, typer.Option(help="Write Table I and the figures at the end.")] = True,
    progress: Annotated[bool, typer.Option(help="Live progress display.")] = True,
    allow_import: Annotated[
        bool,
        typer.Option(
            "--allow-import",
            help="Let the study import and run the code its target.import names (a study file is data: "
            "without this, such a study is refused).",
        ),
    ] = False,
    reuse: Annotated[
        list[Path] | None,
        typer.Option("--reuse", help="Another results directory whose finished units with the same "
                                     "computation are copied in instead of run (repeatable)."),
    ] = None,
) -> None:
    """Run a study (re-running, or --resume, skips finished work)."""
    from sim.errors import ConfigError
    from transfer.study import load_study, run_study, study_from_yaml
    from transfer.study._store import ResultsStore

    with _reported_errors(resumable=True):
        overrides = _overrides(set_)
        if resume:
            if not study_file.is_dir():
                raise ConfigError(f"--resume expects a results directory; {study_file} is not a directory")
            store = ResultsStore(study_file)
            study = study_from_yaml(
                store.study_yaml(), source=str(study_file / "study.yaml"), overrides=overrides or None,
                check_output=False,
            )
            output = output or study_file
        else:
            if study_file.is_dir():
                raise ConfigError(f"{study_file} is a directory; to continue a study there use --resume")
            study = load_study(study_file, overrides=overrides or None)
        result = run_study(
            study,
            output=output,
            executor=executor,
            workers=workers,
            address=address,
            progress=progress,
            report=report,
            allow_import=allow_import,
            reuse=reuse or (),
        )
    reused = f" ({len(result.reused)} of them copied: --reuse)" if result.reused else ""
    typer.echo(
        f"study {result.study.name!r}: {len(result.completed)} unit(s) run, {len(result.skipped)} already "
        f"finished{reused}, {result.seconds:.1f} s -> {result.results}"
    )
    if result.report:
        typer.echo(f"table: {result.report['markdown']}")
        util = result.report.get("robot") or {}
        if "utilisation" in util:
            typer.echo(
                f"robot utilisation: {util['utilisation']:.0%} ({util['episodes']} episodes, "
                f"mean wait {util['mean_wait_seconds']:.1f} s)"
            )
    if result.faults:
        typer.echo(f"link faults: {len(result.faults)} unit restart(s) (RESULTS/faults.json)")


@app.command()
def validate(
    study_file: Annotated[Path, typer.Argument(help="Study YAML.", show_default=False)],
    set_: Annotated[list[str] | None, typer.Option("--set", "-s", help="Override: key.path=value.")] = None,
) -> None:
    """Check a study; print it resolved (every default written out), its hash and its work units."""
    from sim.errors import ConfigError
    from transfer.study import load_study, plan_units

    try:
        study = load_study(study_file, overrides=_overrides(set_) or None)
    except ConfigError as exc:
        raise _fail(exc, 2) from None
    units = plan_units(study)
    kinds: dict[str, int] = {}
    for u in units:
        kinds[u.kind] = kinds.get(u.kind, 0) + 1
    typer.echo(study.to_yaml().rstrip())
    typer.echo(f"# hash: {study.hash()}")
    typer.echo("# units: " + ", ".join(f"{k} x{n}" for k, n in kinds.items()) + f" ({len(units)} in all)")


@app.command()
def status(results: Annotated[Path, typer.Argument(help="Results directory.", show_default=False)]) -> None:
    """Which work units of a results directory are finished."""
    from sim.errors import ConfigError
    from transfer.study import study_status

    try:
        frame = study_status(results)
    except ConfigError as exc:
        raise _fail(exc, 2) from None
    done = int(frame["done"].sum())
    typer.echo(frame.to_string(index=False))
    typer.echo(f"{done}/{len(frame)} units finished")


def _results_check(results: Path) -> None:
    from transfer.study._store import ResultsError, ResultsStore

    if not results.is_dir():
        raise ResultsError(f"{results} is not a directory")
    ResultsStore(results).study_yaml()


@app.command()
def table(
    results: Annotated[Path, typer.Argument(help="Results directory.", show_default=False)],
    confidence: Annotated[float, typer.Option(help="Level of the bootstrap intervals.")] = 0.95,
    n_boot: Annotated[int, typer.Option(help="Bootstrap resamples.")] = 2000,
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="Folder for the tables (default RESULTS/report).")
    ] = None,
) -> None:
    """Table I: first, min, mean and max loss per setup, beside the paper's; Markdown + CSV written."""
    from sim.errors import ConfigError
    from transfer.report import write_report

    try:
        _results_check(results)
        if not 0 < confidence < 1:
            raise ConfigError(f"--confidence must be in (0, 1) (got {confidence})")
        tab, paths = write_report(results, confidence=confidence, n_boot=n_boot, folder=output)
    except (ConfigError, ValueError) as exc:
        raise _fail(exc, 2) from None
    typer.echo(tab.to_markdown())
    util = paths.get("robot") or {}
    if "utilisation" in util:
        typer.echo(
            f"robot utilisation: {util['utilisation']:.0%} of {util['span_seconds']:.0f} s "
            f"({util['episodes']} episodes; mean wait {util['mean_wait_seconds']:.1f} s; "
            f"longest queue {util['max_queue']})"
        )
    if "episodes_discarded" in util:
        typer.echo(
            f"link faults: {util['episodes_discarded']} episode(s) discarded, "
            f"{util['unit_restarts_after_link_faults']} unit restart(s)"
        )
    typer.echo(f"written: {paths['markdown']}, {paths['csv']}, {paths['per_seed']}")


@app.command()
def plot(
    results: Annotated[Path, typer.Argument(help="Results directory.", show_default=False)],
    setup: Annotated[str | None, typer.Option(help="Setup of the trajectory figures (EXP/POLICY).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the trajectory figures.")] = None,
    iterations: Annotated[
        str | None, typer.Option(help="Iterations of the trajectory figures, e.g. 1,5,10.")
    ] = None,
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="Folder (default RESULTS/report).")
    ] = None,
) -> None:
    """Figures: loss per iteration per setup, and per task the state trajectories against the target."""
    from sim.errors import ConfigError
    from transfer.plots import plot_study

    try:
        _results_check(results)
        iters = None
        if iterations:
            try:
                iters = [int(k) for k in iterations.split(",") if k.strip()]
            except ValueError:
                raise ConfigError(
                    f"--iterations is a comma-separated list of integers (got {iterations!r})"
                ) from None
        skipped: list[str] = []
        paths = plot_study(results, setup=setup, seed=seed, iterations=iters, folder=output, skipped=skipped)
    except (ConfigError, ValueError, FileNotFoundError) as exc:
        raise _fail(exc, 2) from None
    for p in paths:
        typer.echo(f"written: {p}")
    for note in skipped:
        typer.echo(f"not drawn: {note}")


@app.command()
def merge(
    slices: Annotated[list[Path], typer.Argument(help="Finished results directories of one study, each with "
                                                      "some of its seeds, tasks or setups.",
                                                 show_default=False)],
    output: Annotated[Path, typer.Option("--output", "-o", help="The merged results directory (new, empty, "
                                                                "or an earlier merge: replaced).")],
    study_file: Annotated[Path | None, typer.Option(
        "--study", help="The study the merge is (its name, setups, seeds, tasks): the slices may be of "
                        "other studies that compute its units the same way. Default: their union.")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", "-s", help="With --study, override a field: key.path=value.")
    ] = None,
    units: Annotated[bool, typer.Option(help="Also copy the slices' unit folders (episode logs: the "
                                             "trajectory figures need them).")] = False,
) -> None:
    """Merge slices of one study (run apart: `--set seeds=[4]`, `--set setups=[...]`, ...) into one results
    directory with its Table I; every report command works on it."""
    from sim.errors import ConfigError
    from transfer.study import ResultsStore, load_study, merge_results

    try:
        if set_ and study_file is None:
            raise ConfigError("--set applies to the study named by --study; give --study FILE")
        study = None if study_file is None else load_study(study_file, overrides=_overrides(set_) or None)
        out = merge_results(slices, output, study=study, units=units)
    except ConfigError as exc:
        raise _fail(exc, 2) from None
    merged = ResultsStore(out).study()
    manifest = ResultsStore(out).manifest() or {}
    differ = [s["unit"] for s in manifest.get("shared", []) if not s["records_agree"]]
    typer.echo(f"merged {len(slices)} slices -> {out} (study {merged.name!r}: tasks {list(merged.tasks)}, "
               f"seeds {list(merged.seeds)}, {len(merged.setups)} setups, hash {merged.hash()}); "
               f"table: {out / 'report' / 'table1.md'}")
    if differ:
        typer.echo(f"note: {len(differ)} shared unit(s) have other records in another slice (taken from the "
                   f"first; e.g. {differ[0]}): manifest.json's 'shared' lists them")


@app.command()
def render(
    results: Annotated[Path, typer.Argument(help="Results directory.", show_default=False)],
    task: Annotated[str, typer.Option("--task", "-t", help="Task number or name (1, u_turn).")],
    setup: Annotated[str, typer.Option("--setup", help="Setup, EXPERIENCE/POLICY.")],
    iteration: Annotated[int, typer.Option("--iteration", "-k", help="Target iteration.")],
    seed: Annotated[int, typer.Option(help="Seed of the run.")] = 0,
    video: Annotated[bool, typer.Option(help="Also write an MP4 video.")] = False,
    output: Annotated[Path | None, typer.Option("--output", "-o", help="Image file.")] = None,
) -> None:
    """A filmstrip (and optionally a video) of the target robot running one iteration's policy."""
    from sim.errors import ConfigError
    from sim.tasks import get_task
    from transfer.study._render import render_iteration

    try:
        _results_check(results)
        number = get_task(task).number
        paths = render_iteration(
            results, task=number, setup=setup, iteration=iteration, seed=seed, video=video, output=output
        )
    except (ConfigError, FileNotFoundError) as exc:
        raise _fail(exc, 2) from None
    for p in paths:
        typer.echo(f"written: {p}")


@app.command("robot-server")
def robot_server(
    robot: Annotated[
        str,
        typer.Option(
            "--robot", help="A target profile (real, parametric, ...) or import:module:factory for a driver."
        ),
    ] = "real",
    listen: Annotated[str, typer.Option("--listen", help="HOST:PORT to serve on.")] = "127.0.0.1:50051",
    token_file: Annotated[
        Path, typer.Option("--token-file", help="The shared token (mode 0600).")
    ] = Path("~/.config/swimgait/robot.token"),
    new_token: Annotated[
        bool, typer.Option("--new-token", help="Create the token file with a fresh token first.")
    ] = False,
    tls_cert: Annotated[Path | None, typer.Option(help="PEM certificate (needed off loopback).")] = None,
    tls_key: Annotated[Path | None, typer.Option(help="PEM private key of the certificate.")] = None,
    step_deadline: Annotated[
        float, typer.Option(help="Seconds of learner silence after which the robot is stopped.")
    ] = 10.0,
) -> None:
    """Serve one robot to the learners of any number of studies (target: {remote: {address: ...}})."""
    from sim.errors import ConfigError
    from sim.remote import RobotServer, read_token, write_token

    try:
        token = write_token(token_file) if new_token else read_token(token_file)
        if robot.startswith("import:"):
            from transfer.study._worker import resolve_factory

            spec = robot[len("import:") :]
            if spec.count(":") != 1:
                raise ConfigError(f"--robot import:module:factory (got {robot!r})")
            target = resolve_factory(spec)()
        else:
            from sim.robots import make_target_robot

            target = make_target_robot(robot)
        server = RobotServer(
            target,
            token=token,
            listen=listen,
            step_deadline=step_deadline,
            tls_cert=None if tls_cert is None else str(tls_cert),
            tls_key=None if tls_key is None else str(tls_key),
        ).start()
    except ConfigError as exc:
        raise _fail(exc, 2) from None
    typer.echo(f"serving {target.name} on {server.address} (token: {token_file.expanduser()}); Ctrl-C stops")
    try:
        server.wait()
    except KeyboardInterrupt:
        server.stop()
        typer.echo("stopped")


@app.command()
def collect(
    output: Annotated[Path, typer.Option("--output", "-o", help="Log folder (gets episodes.parquet).")],
    robot: Annotated[
        str,
        typer.Option(
            "--robot", help="source, a target profile (real, parametric, ...) or import:module:factory."
        ),
    ] = "real",
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes to record.")] = 10,
    commands: Annotated[
        str, typer.Option("--commands", help="random (seeded uniform commands) or a policy JSON file.")
    ] = "random",
    length: Annotated[int, typer.Option("--length", help="Control periods per episode.")] = 20,
    seed: Annotated[
        int, typer.Option(help="Episode k resets with seed + k; random commands use it too.")
    ] = 0,
    allow_import: Annotated[
        bool,
        typer.Option("--allow-import", help="Let --robot import:module:factory import and run that code."),
    ] = False,
) -> None:
    """Record episode logs (the documented Parquet schema) from a robot, as on the real one."""
    from transfer.calibration import collect_logs

    with _reported_errors():
        path = collect_logs(
            robot, episodes, output, commands=commands, length=length, seed=seed, allow_import=allow_import
        )
    typer.echo(f"{episodes} episode(s) of {length} period(s) from {robot} -> {path}")


@app.command()
def calibrate(
    logs: Annotated[
        Path, typer.Argument(help="A log file or a folder of *.parquet logs.", show_default=False)
    ],
    config: Annotated[Path, typer.Option("--config", "-c", help="Calibration YAML (calibrations/six.yaml).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Calibration directory.")],
    workers: Annotated[
        int | None, typer.Option("--workers", "-w", help="Trials evaluated at once (results do not change).")
    ] = None,
    progress: Annotated[bool, typer.Option(help="Live progress display.")] = True,
) -> None:
    """Fit HydroParams entries to logs (optuna; a killed run resumes with the same command)."""
    from transfer.calibration import calibrate as run_calibration
    from transfer.calibration import load_calibration_config

    with _reported_errors(resumable=True):
        cfg = load_calibration_config(config)
        result = run_calibration(logs, cfg, output, workers=workers, progress=progress)
    s = result.summary
    typer.echo(
        f"{s['trials']} trials ({s['stopped']}{', resumed' if result.resumed else ''}); held-out objective "
        f"{s['heldout_before']:.4g} -> {s['heldout_after']:.4g} ({100 * s['heldout_reduction']:.1f} % lower)"
    )
    for w in s["warnings"]:
        typer.echo(f"warning: {w}")
    typer.echo(f"calibrated: {result.paths['calibrated']}; report: {result.paths['report']}")


if __name__ == "__main__":  # pragma: no cover
    app()
