"""`python -m worldmodels.run TAG [FLAGS]`: run the pipeline of an experiment tag, step after step.

A tag's pipeline (`pipeline = [...]` in its file, inherited through `extends`) is by default the five
stages (thesis 3.1.1-3.1.5); some Pommerman tags run fewer and end with an evaluation instead:

    ptc/no-vision/model-lstm, -dnc   random_rollouts, model, dnc_vs_lstm        (thesis 4.3.2, Figure 5.4)
    ptc/mdn-lstm                     random_rollouts, vision, state_reconstruction   (Table 5.3)

Each step runs with `--tag TAG` and the run-time flags given here (`--data_dir`, `--cores`, `--gpu`,
`--seed`, ...; an evaluation gets those it takes). A step whose outputs are already complete for
these settings is skipped (an evaluation then prints its saved table), and an interrupted stage
resumes where it stopped. An evaluation that reads another tag's stage first runs that tag's
pipeline up to it: the dnc-vs-lstm test trains the twin's Model (model-lstm <-> model-dnc), the
reconstruction test the Visions it compares.

    python -m worldmodels.run dtc-quick/mdn-dnc --cores 2
    python -m worldmodels.run ptc-quick/no-vision/model-dnc --cores 2   # rollouts, both Models, the test
    python -m worldmodels.run dtc/mdn-dnc --estimate   # the work, time, disk and memory of each step, first

Before each stage starts, the runner prints its estimate (`worldmodels.estimate`: a second of the
stage's own code timed at its sizes); WORLDMODELS_ESTIMATE=0 leaves it out.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from worldmodels import estimate
from worldmodels.core import tags
from worldmodels.core.artefacts import remove_temporaries
from worldmodels.core.cli import resolve
from worldmodels.core.errors import UserError, report_errors
from worldmodels.core.layout import is_shared, lock_stage, release_locks, stage_dir
from worldmodels.core.settings import STAGES
from worldmodels.stages import SCRIPTS, SECTIONS, flags_taken, load_stage


def run_stage(tag: str, stage: str, flags: list[str], label: str | None = None) -> bool:
    """Run one stage of `tag` unless it is complete for its settings and inputs
    (`worldmodels.core.records`); False if its script is not built. A complete stage whose plots or
    GIFs are missing gets them written again from its artefacts; a stage whose outputs were made from
    other settings or inputs starts over (`--no_resume`), saying why."""
    module = load_stage(stage)
    if module is None:
        return False
    label = label or stage
    runs = [["--tag", tag, *flags]]
    if stage == "test":  # the random agent too, for the comparison of thesis 4.1.1.5
        runs.append([*runs[0], "--random_agent"])
    for argv in runs:
        settings = resolve(stage, argv)
        state = module.status(settings)
        try:
            if state.complete:
                tidy_stage(settings, stage)
                if state.missing:
                    print(f"[{label}] complete; writing its missing {', '.join(state.missing)}")
                    module.write_sidecars(settings)
                else:
                    print(f"[{label}] complete for these settings and inputs; skipped")
                continue
            if state.stale and "--no_resume" not in argv:
                if is_shared(settings, stage):
                    raise UserError(f"{stage_dir(settings, stage)}: {state.reason}, and the folder is another "
                                    f"experiment's (--{stage.split('_')[-1]}_from): run that experiment's tag, "
                                    "or give this one its own folder")
                print(f"[{label}] {state.reason}: starting it over")
                argv = [*argv, "--no_resume"]
            elif state.reason not in ("not started", ""):
                print(f"[{label}] {state.reason}")
            if estimate.enabled():
                print(estimate.stage_line(tag, stage, flags))
            print(f"[{label}] {SCRIPTS[stage]} {' '.join(argv)}")
            module.main(argv)
        finally:
            release_locks()
    return True


def tidy_stage(settings, stage: str) -> None:
    """Remove what interrupted writers left in a complete stage's folder (under its lock)."""
    folder = stage_dir(settings, stage)
    lock_stage(folder)
    for sub in [folder, *[p for p in folder.rglob("*") if p.is_dir()]]:
        remove_temporaries(sub)


def run_upstream(tag: str, until: str, flags: list[str]) -> None:
    """Run the stages of `tag`'s pipeline up to `until`, whose outputs an evaluation of another tag reads."""
    stages = [name for name, *_ in tags.pipeline(tag) if name in STAGES]
    if until not in stages:
        raise UserError(f"{tags.path_of(tag)}: pipeline: no {until} stage, and an evaluation reads {tag}'s {until}")
    for stage in stages[:stages.index(until) + 1]:
        if not run_stage(tag, stage, flags, label=f"{stage} of {tag}"):
            raise UserError(f"{SCRIPTS[stage]} (thesis {SECTIONS[stage]}) is not built yet; {tag}'s {until} needs it")


def run_evaluation(tag: str, name: str, step_flags: list[str], flags: list[str]) -> None:
    """Run an evaluation (`worldmodels.NAME`) of `tag` after the other tags' stages it reads, unless its
    results are complete; either way its table is printed."""
    module = importlib.import_module(f"worldmodels.{name}")  # a program, by its name in the tag's pipeline
    taken, others = flags_taken(module.FLAGS, flags)
    argv = ["--tag", tag, *step_flags, *taken]  # the flags given here last, so they override the tag's
    for other, stage in module.needs(argv):
        run_upstream(other, stage, flags)
    if others:
        print(f"[{name}] not passed to it: {' '.join(others)}")
    if module.is_complete(argv):
        print(f"[{name}] complete for these settings and inputs; skipped")
        module.print_saved(argv)
    else:
        print(f"[{name}] python -m worldmodels.{name} {' '.join(argv)}")
        module.main(argv)


def check_pipeline(tag: str, flags: list[str]) -> None:
    """Resolve the settings of every step of `tag`'s pipeline (and of the other tags' stages its
    evaluations read), so that a bad value anywhere fails before the first stage starts."""
    for name, *step_flags in tags.pipeline(tag):
        if name in STAGES:
            resolve(name, ["--tag", tag, *flags])
            continue
        module = importlib.import_module(f"worldmodels.{name}")
        taken, _ = flags_taken(module.FLAGS, flags)
        for other, stage in module.needs(["--tag", tag, *step_flags, *taken]):
            for upstream in [n for n, *_ in tags.pipeline(other) if n in STAGES][:STAGES.index(stage) + 1]:
                resolve(upstream, ["--tag", other, *flags])


def run(tag: str, flags: list[str]) -> list[str]:
    """Run the steps of `tag`'s pipeline; return the names of those that ran or were complete."""
    steps = tags.pipeline(tag)  # an unknown tag or a bad pipeline fails here, before any work
    check_pipeline(tag, flags)
    done = []
    for name, *step_flags in steps:
        if name not in STAGES:
            run_evaluation(tag, name, step_flags, flags)
        elif not run_stage(tag, name, flags):
            print(f"{SCRIPTS[name]} (thesis {SECTIONS[name]}) is not built yet: the pipeline stops "
                  f"after {', '.join(done) or 'nothing'}.")
            break
        done.append(name)
    if "test" in done:
        load_stage("test").print_table(stage_dir(resolve("test", ["--tag", tag, *flags]), "test"))
    return done


@report_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tag", help="the experiment tag (python -m worldmodels.tags lists them, and shows "
                                    "a tag's pipeline), or a tag file of your own, PATH.toml")
    parser.add_argument("flags", nargs=argparse.REMAINDER,
                        help="run-time flags passed to every step, e.g. --data_dir DIR --cores N; with "
                             "--estimate among them, print what each step will do and cost here instead "
                             "(worldmodels.estimate), running nothing")
    args = parser.parse_args(argv)
    if "--estimate" in args.flags:
        flags = [f for f in args.flags if f != "--estimate"]
        check_pipeline(args.tag, flags)  # an unknown tag or a bad value fails here, before any calibration
        estimate.print_estimate(args.tag, flags)
        return
    run(args.tag, args.flags)


if __name__ == "__main__":
    main(sys.argv[1:])
