"""The ``birl`` command line.

    birl demo                         the embedded default: Object-World setting 2 → HTML report
    birl experiment objectworld ...   a settings × methods × trials sweep (Dask), resumable
    birl report RUN_DIR               rebuild a run folder's tables, figures and HTML index
    birl simulate-i80 ...             SUMO simulation of the I-80 on-ramp → NGSIM text format
    birl ngsim extract FILE ...       A–B–C merge scenarios from an NGSIM file
    birl highway fit ...              BIRL on the 625-state merge problem, per scenario
    birl carfollowing fit ...         car following: fit on training pairs, score test pairs
    birl carfollowing evaluate DIR    score a saved car-following fit on any pairs file
    birl carfollowing crossvalidate   k-fold cross-validation of car following over pairs

**Exit status.**

==  ==========================================================================================
0   done; for ``birl experiment``: every trial of the sweep finished
1   the work failed: some trial failed (the count and the first error are printed last), or
    an input or run file is corrupt or unreadable (a truncated ``.gz`` or ``.nc``, a damaged
    record or manifest; the message names the file)
2   usage error: a bad option or argument, a path of the wrong kind (a folder where a file is
    expected, an output folder under a regular file), a run folder that another sweep holds
    (the message gives the holder's pid, host and start time) or that holds another
    configuration, a ``--scheduler`` that does not answer within ``--scheduler-timeout``, an
    optional extra the command needs that is not installed (the message names the ``pip
    install 'birl[...]'`` that installs it)
==  ==========================================================================================

These expected errors end with one line ``error: ...`` on stderr that says what was wrong
(errors of birl's own checks on arguments and inputs, ``ValueError``/``TypeError`` raised by a
``raise`` in birl, count as expected). Any other exception is a bug and keeps its traceback
(exit status 1); ``birl --debug COMMAND`` prints the traceback of the expected errors too,
with the same exit status. Ctrl-C ends with "aborted" and exit status 130. Warnings of birl
(e.g. a bad file found and recomputed on resume) are one ``warning: ...`` line each. An error
raised by a check of birl's on an option's value names the option as it is typed
(``--samples``, not the Python parameter ``num_samples``).

``birl --version`` prints the version.
"""

from __future__ import annotations

import contextlib
import linecache
import os
import re
import sys
import traceback
import warnings
import zlib
from pathlib import Path

import typer
import typer.main
from typer.core import TyperArgument, TyperOption

from birl.compilation_cache import enable_compilation_cache

# Plain (click-style) help: no boxes that cut long option names and defaults at 80 columns.
app = typer.Typer(
    help="Bayesian inverse reinforcement learning with continuous actions.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
ngsim_app = typer.Typer(
    help="NGSIM I-80 data: extract merge scenarios.", no_args_is_help=True, rich_markup_mode=None
)
highway_app = typer.Typer(
    help="Highway on-ramp merge (625-state BIRL).", no_args_is_help=True, rich_markup_mode=None
)
cf_app = typer.Typer(
    help="Car following on the real I-80 pairs.", no_args_is_help=True, rich_markup_mode=None
)
app.add_typer(ngsim_app, name="ngsim")
app.add_typer(highway_app, name="highway")
app.add_typer(cf_app, name="carfollowing")


class UsageError(Exception):
    """A user-facing error in the command line: printed as one line, exit code 2."""


class InputError(Exception):
    """An input file that cannot be read: printed as one line, exit code 1."""


_STATE = {"debug": False}

#: Replaced by the registered method names when the help is shown (the registry imports JAX).
_METHODS_HELP = "{registered methods}"


def _registered_methods() -> str:
    from birl.experiments.methods import UNAVAILABLE, available_methods

    text = ", ".join(available_methods())
    if UNAVAILABLE:
        text += f" (not available in this installation: {', '.join(UNAVAILABLE)})"
    return text


class _PlainOption(TyperOption):
    """An option shown as ``--trials N``, not typer's ``--trials <int range>``."""

    def display_type_rich(self, ctx):
        if self.is_flag or self.count:
            return None
        return self.metavar or self.type.name.upper()

    def get_help_record(self, ctx):
        if self.help and _METHODS_HELP in self.help:
            self.help = self.help.replace(_METHODS_HELP, _registered_methods())
        return super().get_help_record(ctx)


class _PlainArgument(TyperArgument):
    """An argument shown as ``DOMAIN``, not typer's ``{domain}`` and ``domain <str>``."""

    def display_type_rich(self, ctx):
        return None

    def _usage_display_name(self) -> str:
        name = self.metavar or self.name.upper()
        name = name if self.required else f"[{name}]"
        return name if self.nargs == 1 else f"{name}..."


def _plain(command) -> None:
    """Give the parameters of ``command`` and its subcommands the plain help of the classes
    above (typer builds them as ``TyperOption``/``TyperArgument``)."""
    for param in command.params:
        if type(param) is TyperOption:
            param.__class__ = _PlainOption
        elif type(param) is TyperArgument:
            param.__class__ = _PlainArgument
    for sub in getattr(command, "commands", {}).values():
        _plain(sub)


def _command():
    """The click command of :data:`app`, with plain help."""
    command = typer.main.get_command(app)
    _plain(command)
    return command


def _print_version(value: bool) -> None:
    if value:
        from birl import __version__

        print(f"birl {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: bool = typer.Option(
        False, "--debug", help="show the traceback of expected errors too (bad input, ...)"
    ),
    version: bool = typer.Option(
        False,
        "--version",
        is_eager=True,
        expose_value=False,
        callback=_print_version,
        help="print the version and exit",
    ),
):
    """Bayesian inverse reinforcement learning with continuous actions."""
    _STATE["debug"] = debug
    if (threads := os.environ.get("BIRL_XLA_THREADS")) is not None:
        from birl.xla_threads import set_xla_cpu_threads

        try:
            set_xla_cpu_threads(int(threads))
        except ValueError:
            raise UsageError(
                f"BIRL_XLA_THREADS must be an integer >= 1 (XLA's CPU pool threads); got "
                f"{threads!r}"
            ) from None


@contextlib.contextmanager
def _flags(**flags: str):
    """Errors of birl's own checks inside name the options as typed: ``_flags(num_samples=
    "--samples")`` turns "num_samples (10) must be ..." into "--samples (10) must be ..."."""
    try:
        yield
    except (ValueError, TypeError) as err:
        if not _raised_by_birl(err):
            raise
        text = str(err)
        for name, flag in flags.items():
            text = re.sub(rf"(?<![\w.-]){re.escape(name)}(?!\w)", flag, text)
        if text == str(err):
            raise
        raise UsageError(text) from err


def _check_input_file(path: Path, what: str = "file") -> None:
    """A usage error unless ``path`` is an existing file (not a folder)."""
    if not path.exists():
        raise UsageError(f"no such {what}: {path}")
    if path.is_dir():
        raise UsageError(f"{path} is a folder; expected a {what}")


def _check_output_folder(path: Path, option: str = "--out") -> None:
    """A usage error when the output folder ``path`` is a file or lies under a file."""
    for parent in (path, *path.parents):
        if parent.exists():
            if not parent.is_dir():
                where = "is a file" if parent == path else f"is under {parent}, a file"
                raise UsageError(f"{option} {path} {where}; expected a folder")
            return


def _check_output_file(path: Path, option: str = "--out") -> None:
    """A usage error when the output file ``path`` is a folder or lies under a file."""
    if path.is_dir():
        raise UsageError(f"{option} {path} is a folder; expected a file name")
    _check_output_folder(path.parent, f"the folder of {option} {path}:")


def _read_error(path: Path, err: BaseException) -> InputError:
    """``InputError`` naming ``path`` for an error raised while reading it."""
    message = str(err) or type(err).__name__
    if isinstance(err, EOFError):
        message = f"the file ends too early, truncated? ({message})"
    elif isinstance(err, zlib.error | OSError) and "gzip" not in message.lower():
        message = f"{type(err).__name__}: {message}"
    if str(path) not in message:
        message = f"cannot read {path}: {message}"
    return InputError(message)


@app.command()
def demo(
    out: Path = typer.Option(
        Path("reports/demo"), metavar="FOLDER", help="folder of the HTML report"
    ),
    seed: int = typer.Option(
        0, metavar="SEED", help="root seed of the world, demonstrations and chains"
    ),
    samples: int = typer.Option(
        20_000,
        min=1,
        metavar="N",
        help="iterations per chain of the first round after warm-up (the chains are extended, "
        "doubling, until R-hat <= 1.05 and bulk ESS >= 400, or --max-samples)",
    ),
    max_samples: int = typer.Option(
        320_000, min=1, metavar="N", help="cap on the iterations per chain after warm-up"
    ),
    warmup: int = typer.Option(
        5000, min=0, metavar="N", help="warm-up iterations per chain (the step adapts)"
    ),
    thinning: int = typer.Option(
        20, min=1, metavar="N", help="keep every n-th iteration (a divisor of --samples)"
    ),
    highway: bool = typer.Option(True, help="also run the highway pipeline on the shipped file"),
    progress: bool = typer.Option(True, help="show a progress bar while sampling"),
):
    """Run BIRL on the embedded default (thesis Object-World setting 2) and write a report."""
    from birl.demo import run_demo

    _check_output_folder(out)
    if samples % thinning:
        raise UsageError(f"--samples ({samples}) must be a multiple of --thinning ({thinning})")
    with _flags(
        num_samples="--samples",
        num_warmup="--warmup",
        thinning="--thinning",
        max_samples="--max-samples",
    ):
        run_demo(
            out,
            seed=seed,
            num_warmup=warmup,
            num_samples=samples,
            max_samples=max_samples,
            thinning=thinning,
            progress=progress,
            highway=highway,
        )


def _driving(metavar: str, text: str, **kwargs):
    """An option of the driving domains' sweeps only."""
    return typer.Option(None, metavar=metavar, help=f"carfollowing, merge: {text}", **kwargs)


@app.command()
def experiment(
    domain: str = typer.Argument(
        ...,
        metavar="DOMAIN",
        help="objectworld (Table 6.1), carfollowing (folds over the I-80 pairs) or merge "
        "(folds over the on-ramp scenarios)",
    ),
    settings: str = typer.Option(
        None, metavar="LIST", help="settings, e.g. '1-5' or '1,3,5' (default: all; driving: 1)"
    ),
    trials: int = typer.Option(
        None,
        min=1,
        metavar="N",
        help="trials per setting (default 100); carfollowing, merge: the folds K (default 5)",
    ),
    methods: str = typer.Option(
        None,
        metavar="LIST",
        help="comma-separated methods (default birl-exact,gpirl,maxent), of: "
        + _METHODS_HELP
        + "; carfollowing, merge: birl-boltzmann, birl-optimal, birl-predictive, idm (the "
        "default), constant-speed, behaviour-cloning",
    ),
    out: Path = typer.Option(
        Path("runs/table61"), metavar="FOLDER", help="run folder (resumed if it exists)"
    ),
    scheduler: str = typer.Option(
        None, metavar="ADDRESS", help="address of an existing Dask scheduler, e.g. tcp://host:8786"
    ),
    scheduler_timeout: float = typer.Option(
        5.0,
        min=0.1,
        metavar="SECONDS",
        help="seconds to wait for --scheduler to answer before giving up",
    ),
    workers: int = typer.Option(
        2,
        min=0,
        metavar="N",
        help="Dask LocalCluster worker processes (the experiments extra); 0: run the trials "
        "in this process",
    ),
    root_seed: int = typer.Option(
        0, metavar="SEED", help="root seed every trial's seed derives from"
    ),
    progress: bool = typer.Option(True, help="progress bar over trials"),
    data: Path = _driving("FILE", "a pairs file; merge: an NGSIM file (default: shipped)"),
    folds: int = _driving("K", "folds (default --trials)", min=2),
    warmup: int = _driving("N", "warm-up iterations per chain (default 500)", min=0),
    samples: int = _driving("N", "first round's iterations per chain (default 1000)", min=4),
    max_samples: int = _driving("N", "cap on the iterations per chain (4 × --samples)", min=4),
    sampler: str = _driving(
        "NAME", "BIRL's sampler: policywalk (default) or nuts (as `birl carfollowing fit`)"
    ),
    prior: str = _driving("NAME", "BIRL's reward prior: uniform (default) or gp"),
):
    """Run a sweep of settings × methods × trials; each trial is saved as it finishes.

    In carfollowing and merge a trial is a cross-validation fold: one fit per fold scores
    every method on the fold's held-out pairs (scenarios).

    Exit status 0 when every trial finished, 1 when some failed, 2 for a usage error (a run
    folder in use by another sweep included).
    """
    from birl.experiments import experiment_command, parse_methods, parse_settings
    from birl.experiments.domains import get_domain

    driving = dict(data=data, folds=folds, num_warmup=warmup, num_samples=samples,
                   max_samples=max_samples, sampler=sampler, prior=prior)  # fmt: skip
    try:
        spec = get_domain(domain)
        parse_settings(spec.settings if settings is None else settings, domain)
        parse_methods(spec.default_methods if methods is None else methods, domain)
        given = [f"--{k.replace('num_', '').replace('_', '-')}" for k, v in driving.items()
                 if v is not None]  # fmt: skip
        if not spec.grouped and given:
            raise ValueError(f"{', '.join(given)}: only for carfollowing and merge")
    except ValueError as err:
        raise UsageError(str(err)) from err
    if data is not None:
        _check_input_file(data, "data file")
    if methods is None and not spec.grouped:
        methods = "birl-exact,gpirl,maxent"
    _check_output_folder(out)
    with _flags(
        root_seed="--root-seed",
        scheduler_timeout="--scheduler-timeout",
        workers="--workers",
        num_samples="--samples",
        num_warmup="--warmup",
        max_samples="--max-samples",
        folds="--folds",
        trials="--trials",
        sampler="--sampler",
        prior="--prior",
    ):
        domain_config = None
        if spec.grouped:
            from birl.experiments.driving_trials import trial_config

            domain_config = trial_config(domain, **driving)
        code = experiment_command(
            domain=domain,
            settings=settings,
            trials=trials,
            methods=methods,
            domain_config=domain_config,
            out=str(out),
            scheduler=scheduler,
            workers=workers,
            root_seed=root_seed,
            progress=progress,
            scheduler_timeout=scheduler_timeout,
        )
    raise typer.Exit(code=int(code or 0))


@app.command()
def report(
    run_dir: Path = typer.Argument(
        ..., metavar="RUN_DIR", help="a run folder written by `birl experiment`"
    ),
    with_runs: list[Path] = typer.Option(
        None,
        "--with",
        metavar="RUN_DIR",
        help="another run folder (same domain and root seed) whose methods join the tables, "
        "e.g. an expensive method run on fewer trials; repeatable",
    ),
    out: Path = typer.Option(
        None, metavar="FOLDER", help="report folder (default: RUN_DIR/report)"
    ),
    figures: bool = typer.Option(True, help="draw the reward maps and trace plots"),
    reference: Path = typer.Option(
        None,
        "--reference",
        metavar="TRIALS_CSV",
        help="a report's trials.csv (same root seed) whose GPIRL rows join the tables for "
        "the trials this run has, for a paired comparison",
    ),
):
    """Rebuild the ILE tables, figures, diagnostics and HTML index of a run folder."""
    from birl.experiments import build_report

    for folder in (run_dir, *(with_runs or ())):
        if not folder.exists():
            raise UsageError(f"run folder {folder} does not exist")
        if not folder.is_dir():
            raise UsageError(f"run folder {folder} is a file; expected a folder")
    if out is not None:
        _check_output_folder(out)
    if reference is not None and not reference.is_file():
        raise UsageError(f"--reference {reference} is not a file; expected a trials.csv")
    index = build_report(
        run_dir,
        out,
        extra_runs=tuple(with_runs or ()),
        figures=figures,
        reference_trials=reference,
    )
    print(f"report written to {index}")


@app.command("simulate-i80")
def simulate_i80(
    minutes: float = typer.Option(
        5.0, min=0.1, metavar="MINUTES", help="recorded simulated minutes"
    ),
    seed: int = typer.Option(0, metavar="SEED", help="SUMO and demand seed"),
    out: Path = typer.Option(
        Path("i80_sim.txt.gz"), metavar="FILE", help="output file (.gz = compressed)"
    ),
    lanes: str = typer.Option(
        None, metavar="LIST", help="comma-separated NGSIM lanes to keep, e.g. '6,7'"
    ),
    warmup_s: float = typer.Option(
        300.0, min=0.0, metavar="SECONDS", help="simulated warm-up seconds"
    ),
):
    """Simulate the I-80 Powell Street on-ramp with SUMO; write the 18-column NGSIM format."""
    from birl.domains.i80sim import simulate_i80_command

    _check_output_file(out)
    with _flags(warmup_s="--warmup-s", minutes="--minutes", lanes="--lanes"):
        simulate_i80_command(
            minutes=minutes, seed=seed, out=str(out), lanes=lanes, warmup_s=warmup_s
        )


def main(argv=None) -> None:
    """Entry point of the ``birl`` script (``python -m birl``); see the module docstring for
    the exit status."""
    _STATE["debug"] = False
    if cache := os.environ.get("BIRL_COMPILATION_CACHE"):
        enable_compilation_cache(cache)
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning(warnings.showwarning)
        try:
            code = _command().main(args=argv, prog_name="birl", standalone_mode=False)
        except SystemExit:
            raise
        except BaseException as e:  # sorted by _exit_status; a bug is re-raised as it is
            status = _exit_status(e)
            if status is None:
                raise
            if _STATE["debug"] and not isinstance(e, typer.Exit):
                traceback.print_exc()
            if status == 130:
                print("aborted", file=sys.stderr)
            elif not isinstance(e, typer.Exit) and _one_line(e):  # "": the help was shown
                print(f"error: {_one_line(e)}", file=sys.stderr)
            sys.exit(status)
    # click returns the code of ``typer.Exit`` (and a command's return value) instead of
    # exiting when it is not in standalone mode
    if isinstance(code, int) and not isinstance(code, bool) and code != 0:
        sys.exit(code)


def _exit_status(e: BaseException) -> int | None:
    """The exit status of an expected error, ``None`` for a bug (it keeps its traceback)."""
    if isinstance(e, typer.Exit):
        return e.exit_code
    if isinstance(e, KeyboardInterrupt):
        return 130
    if isinstance(e, typer.Abort):  # click turns EOFError and KeyboardInterrupt into Abort
        cause = e.__cause__ or e.__context__
        return 1 if isinstance(cause, EOFError) else 130
    if isinstance(e, UsageError):
        return 2
    if isinstance(e, InputError):
        return 1
    status = getattr(type(e), "exit_status", None)
    if isinstance(status, int) and isinstance(e, Exception):
        return status  # birl's own errors: corrupt files, run folders, the scheduler
    if isinstance(e, Exception) and _is_click_exception(e):
        return e.exit_code  # the option parser: a bad value, a missing argument (2)
    if isinstance(e, ValueError | TypeError | FileNotFoundError) and _raised_by_birl(e):
        return 2  # a check of birl's on an argument or an input, with its message
    if isinstance(e, OSError) and e.filename is not None:
        return 1  # the system refused a file (permission, a folder for a file, ...)
    return None


def _one_line(e: BaseException) -> str:
    if isinstance(e, typer.Abort):
        cause = e.__cause__ or e.__context__
        return f"unexpected end of the input ({cause}); is a file truncated?"
    if isinstance(e, Exception) and _is_click_exception(e):
        return " ".join(e.format_message().split())
    text = str(e) or type(e).__name__
    return " ".join(text.split())


def _raised_by_birl(e: BaseException) -> bool:
    """Whether ``e`` comes from a ``raise`` statement in birl's own code (a deliberate check
    with a message), not from a library or the interpreter (a bug, keep its traceback)."""
    tb = e.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    module = tb.tb_frame.f_globals.get("__name__", "")
    if module != "birl" and not module.startswith("birl."):
        return False
    line = linecache.getline(tb.tb_frame.f_code.co_filename, tb.tb_lineno).strip()
    return line.startswith("raise ")


def _show_warning(default):
    """``warnings.showwarning`` that prints birl's own warnings as one ``warning:`` line."""
    root = str(Path(__file__).resolve().parent)

    def show(message, category, filename, lineno, file=None, line=None):
        if str(Path(filename).resolve()).startswith(root):
            print(f"warning: {message}", file=sys.stderr if file is None else file)
        else:
            default(message, category, filename, lineno, file, line)

    return show


def _is_click_exception(e: Exception) -> bool:
    """Click's ``ClickException``, from ``click`` or from the copy typer ≥ 0.29 vendors."""
    return any(c.__name__ == "ClickException" for c in type(e).__mro__) and hasattr(
        e, "format_message"
    )


# the driving commands register themselves on ngsim_app, highway_app and cf_app
from birl import cli_driving  # noqa: E402, F401
