"""`python -m worldmodels.run TAG`: the steps of the tag's pipeline in order, complete ones skipped."""

from __future__ import annotations

import numpy as np
import pytest

from worldmodels import dnc_vs_lstm, run
from worldmodels.core import tags
from worldmodels.core.artefacts import load_npz, save_npz
from worldmodels.core.errors import UserError
from worldmodels.core.settings import STAGES


def test_run_goes_through_the_built_stages_and_skips_complete_ones(tmp_path, capsys):
    flags = ["--data_dir", str(tmp_path), "--cores", "1"]
    done = run.run("smoke/DoomTakeCover", flags)
    assert done == ["random_rollouts", "vision", "model", "controller", "test"]
    folder = tmp_path / "DoomTakeCover" / "smoke-DoomTakeCover"
    assert (folder / "model" / "model.npz").exists()
    capsys.readouterr()
    run.run("smoke/DoomTakeCover", flags)
    out = capsys.readouterr().out
    for stage in ("random_rollouts", "vision", "model", "controller", "test"):
        assert f"[{stage}] complete for these settings and inputs; skipped" in out
    assert "random agent" in out and "trained agent" in out  # the final table


def test_an_unknown_tag_fails_before_any_work(tmp_path):
    with pytest.raises(UserError, match="--tag smoke/Pong: unknown tag"):
        run.run("smoke/Pong", ["--data_dir", str(tmp_path)])
    assert not tmp_path.joinpath("DoomTakeCover").exists()


# ------------------------------------------------------------------------ pipelines other than the five stages

NO_VISION = "smoke/no-vision/model-dnc"


def test_the_no_vision_dnc_tag_runs_rollouts_both_models_and_the_dnc_vs_lstm_test(tmp_path, capsys):
    flags = ["--data_dir", str(tmp_path), "--cores", "1"]
    assert run.run(NO_VISION, flags) == ["random_rollouts", "model", "dnc_vs_lstm"]
    pomme = tmp_path / "PommeTeamCompetition"
    models = {kind: pomme / f"smoke-no-vision-model-{kind}" / "model" / "model.npz" for kind in ("lstm", "dnc")}
    assert all(path.exists() for path in models.values())  # its own Model and the LSTM twin's
    folder = pomme / "smoke-no-vision-model-dnc" / "test"
    assert (folder / "dnc_vs_lstm.csv").read_text().startswith("part,label,lstm,dnc,random,")
    assert not any(p.name in ("vision", "controller") for p in pomme.rglob("*"))  # no Vision, no controller
    out = capsys.readouterr().out
    assert "[model of smoke/no-vision/model-lstm] model.py --tag smoke/no-vision/model-lstm" in out
    table = out[out.index("Share of"):]
    assert "LSTM" in table and "DNC" in table and "position matches board" in table

    run.run(NO_VISION, flags)  # everything complete: skipped, and the saved table printed again
    out = capsys.readouterr().out
    for step in ("random_rollouts", "model", "model of smoke/no-vision/model-lstm"):
        assert f"[{step}] complete for these settings and inputs; skipped" in out
    assert "[dnc_vs_lstm] complete for these settings and inputs; skipped" in out
    assert out[out.index("Share of"):] == table.split("written:")[0]

    weights = load_npz(models["lstm"])  # another LSTM than the results are of: they are not current
    save_npz(models["lstm"], {k: v * 1.01 if v.dtype == np.float32 else v for k, v in weights.items()
                              if k != "settings"}, weights["settings"])
    assert not dnc_vs_lstm.is_complete(["--tag", NO_VISION, *flags])
    run.run(NO_VISION, flags)  # the LSTM's stage writes its own Model again; then the results are its
    out = capsys.readouterr().out
    assert "model.npz is not the file this stage wrote (changed or corrupt); it is written again" in out
    assert "[dnc_vs_lstm] complete for these settings and inputs; skipped" in out


def test_the_reconstruction_test_runs_after_the_visions_it_compares(tmp_path, monkeypatch, capsys):
    declared = tags.pipeline

    def pipeline(name):  # the smoke VAE with ptc/mdn-lstm's pipeline (Table 5.3), on one game
        if name == "smoke/PommeTeamCompetition":
            return (("random_rollouts",), ("vision",),
                    ("state_reconstruction", "--compare", "smoke/vision-ae/mdn-lstm", "--games", "1"))
        return declared(name)

    monkeypatch.setattr(tags, "pipeline", pipeline)
    flags = ["--data_dir", str(tmp_path), "--cores", "1"]
    assert run.run("smoke/PommeTeamCompetition", flags) == ["random_rollouts", "vision", "state_reconstruction"]
    pomme = tmp_path / "PommeTeamCompetition"
    assert (pomme / "smoke-vision-ae-mdn-lstm" / "vision" / "vision.npz").exists()  # the AE it compares
    csv = (pomme / "smoke-PommeTeamCompetition" / "vision" / "reconstruction.csv").read_text()
    assert "ae (smoke-vision-ae-mdn-lstm)" in csv.splitlines()[0]
    assert not (pomme / "smoke-PommeTeamCompetition" / "model").exists()
    capsys.readouterr()
    run.run("smoke/PommeTeamCompetition", flags)
    out = capsys.readouterr().out
    assert "[vision of smoke/vision-ae/mdn-lstm] complete for these settings and inputs; skipped" in out
    assert "[state_reconstruction] complete for these settings and inputs; skipped" in out
    assert "Table 5.3" in out and "ae (smoke-vision-ae-mdn-lstm)" in out  # the saved table


@pytest.mark.parametrize("tag, steps", [
    ("ptc/mdn-lstm", [("random_rollouts",), ("vision",),
                      ("state_reconstruction", "--compare", "ptc/vision-ae/mdn-lstm")]),
    ("ptc-quick/mdn-lstm", [("random_rollouts",), ("vision",),
                            ("state_reconstruction", "--compare", "ptc-quick/vision-ae/mdn-lstm")]),
    *[(tag, [("random_rollouts",), ("model",), ("dnc_vs_lstm",)])
      for tag in ("ptc/no-vision/model-lstm", "ptc/no-vision/model-dnc", "ptc-quick/no-vision/model-lstm",
                  "ptc-quick/no-vision/model-dnc", "smoke/no-vision/model-lstm", "smoke/no-vision/model-dnc")],
    *[(tag, [(stage,) for stage in STAGES])
      for tag in ("ptc/vision-ae/mdn-lstm", "ptc/vision-ae/mdn-lstm-simpleagent", "ptc-quick/vision-ae/mdn-lstm",
                  "smoke/PommeTeamCompetition", "dtc/mdn-dnc", "cr0-quick/mdn-lstm")],
])
def test_run_goes_through_the_pipeline_the_tag_declares(tag, steps, monkeypatch):
    ran = []
    monkeypatch.setattr(run, "run_stage", lambda tag_, stage, flags: ran.append((stage,)) or True)
    monkeypatch.setattr(run, "run_evaluation", lambda tag_, name, step_flags, flags: ran.append((name, *step_flags)))
    monkeypatch.setattr(run, "load_stage", lambda stage: type("Test", (), {"print_table": lambda folder: None}))
    assert tags.pipeline(tag) == tuple(steps)
    assert run.run(tag, []) == [name for name, *_ in steps]
    assert ran == steps


def test_a_bad_pipeline_step_is_one_line_naming_the_tag_file_and_the_step(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(tags, "TAGS_DIR", tmp_path / "tags")
    path = tmp_path / "tags" / "bad.toml"
    path.parent.mkdir()
    path.write_text('description = "bad"\npipeline = ["random_rollouts", "modle", "dnc_vs_lstm"]\n')
    with pytest.raises(SystemExit) as exit_:
        run.main(["bad", "--data_dir", str(tmp_path / "data")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err == f"error: {path}: pipeline: unknown step 'modle' (known: {', '.join(tags.STEPS)})\n"
    assert not (tmp_path / "data").exists()  # nothing ran
