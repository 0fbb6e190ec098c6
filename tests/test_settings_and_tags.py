"""Settings resolution (defaults < tag < flags), the tag files, and their errors."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
import torch

from tests.conftest import ROOT
from worldmodels.core import devices, tags
from worldmodels.core.cli import resolve
from worldmodels.core.devices import torch_device
from worldmodels.core.errors import USER_ERRORS, UserError
from worldmodels.core.settings import SETTINGS, RolloutSettings, identity

THESIS_TAGS = ["cr0/mdn-lstm", "dtc/mdn-lstm", "dtc/mdn-dnc", "dtc/mdn-lstm-1epoch", "ptc/mdn-lstm",
               "ptc/vision-ae/mdn-lstm", "ptc/vision-ae/mdn-lstm-simpleagent",
               "ptc/no-vision/model-lstm", "ptc/no-vision/model-dnc"]


def write_tag(monkeypatch, tmp_path, name: str, text: str) -> None:
    """Point the tag folder at tmp_path and write one tag file there."""
    monkeypatch.setattr(tags, "TAGS_DIR", tmp_path)
    path = tmp_path / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_every_thesis_experiment_and_its_twins_exist():
    names = tags.names()
    for name in THESIS_TAGS + ["dtc-quick/mdn-lstm", "dtc-quick/mdn-dnc", "cr0-quick/mdn-lstm",
                               "smoke/CarRacing", "smoke/DoomTakeCover", "smoke/PommeTeamCompetition"]:
        assert name in names


@pytest.mark.parametrize("name", tags.names())
def test_every_tag_resolves_for_every_stage(name):
    tag = tags.load(name)
    assert tag.description
    for section in tag.values.values():
        for _, source in section.values():
            assert source  # every value says where it comes from
    for stage in SETTINGS:
        settings = resolve(stage, ["--tag", name])
        assert settings.tag == name
        assert settings.experiment_name == name.replace("/", "-")


def test_values_come_from_the_thesis_tables():
    dnc = resolve("model", ["--tag", "dtc/mdn-dnc"])
    assert (dnc.model_type, dnc.hidden_dim, dnc.learning_rate) == ("dnc", 512, 1e-4)  # Table 4.7
    assert (dnc.memory_slots, dnc.memory_width, dnc.read_heads) == (256, 64, 4)
    assert dnc.predict_done and dnc.z_dim == 64  # inherited from dtc/mdn-lstm (Tables 4.4, 4.5)
    controller = resolve("controller", ["--tag", "dtc/mdn-lstm"])
    assert (controller.lambda_, controller.mu, controller.trials) == (64, 0.25, 16)  # Table 4.6
    assert controller.curriculum == (500, 10) and controller.temperature == 1.15
    assert resolve("controller", ["--tag", "dtc/mdn-dnc"]).temperature == 4.0  # thesis 4.2.2.4
    car = resolve("random_rollouts", ["--tag", "cr0/mdn-lstm"])
    assert car.game == "CarRacing" and car.force_actions and car.num_rollouts == 10_000


def test_precedence_defaults_then_tag_then_flags():
    assert resolve("model", []).hidden_dim == 256  # default
    assert resolve("model", ["--tag", "dtc/mdn-lstm"]).hidden_dim == 512  # the tag
    assert resolve("model", ["--tag", "dtc/mdn-lstm", "--hidden_dim", "64"]).hidden_dim == 64  # the flag
    assert resolve("model", ["--hidden_dim", "64", "--tag", "dtc/mdn-lstm"]).hidden_dim == 64  # any order
    # A flag can switch a tag's boolean off.
    assert not resolve("model", ["--tag", "dtc/mdn-lstm", "--no-predict_done"]).predict_done


def test_a_stage_section_overrides_common(monkeypatch, tmp_path):
    write_tag(monkeypatch, tmp_path, "t", """
description = "x"
[common]
snapshot_interval = { value = 3, source = "a" }
[vision]
snapshot_interval = { value = 7, source = "b" }
""")
    assert resolve("vision", ["--tag", "t"]).snapshot_interval == 7
    assert resolve("model", ["--tag", "t"]).snapshot_interval == 3


def test_extends_merges_the_parent(monkeypatch, tmp_path):
    write_tag(monkeypatch, tmp_path, "base", """
description = "base"
[model]
hidden_dim = { value = 32, source = "a" }
mixtures = { value = 3, source = "a" }
""")
    (tmp_path / "child.toml").write_text("""
description = "child"
extends = "base"
[model]
mixtures = { value = 7, source = "b" }
""")
    settings = resolve("model", ["--tag", "child"])
    assert (settings.hidden_dim, settings.mixtures) == (32, 7)


@pytest.mark.parametrize("body, message", [
    ('[model]\nhiden_dim = { value = 3, source = "a" }', "unknown setting 'hiden_dim' for model"),
    ('[model]\nhidden_dim = { value = "big", source = "a" }', "expected an integer, got 'big'"),
    ('[model]\npredict_done = { value = 1, source = "a" }', "expected true or false, got 1"),
    ('[model]\nhidden_dim = 3', "expected { value = ..., source"),
    ('[modle]\nhidden_dim = { value = 3, source = "a" }', "unknown section"),
    ('[common]\ncores = { value = 3, source = "a" }', "run-time flag"),
    ('[controller]\ncurriculum = { value = [1, 2, 3], source = "a" }', "expected a list of 2 integers"),
])
def test_bad_tag_files_name_the_file_and_key(monkeypatch, tmp_path, body, message):
    write_tag(monkeypatch, tmp_path, "bad", f'description = "bad"\n{body}\n')
    with pytest.raises(UserError, match="bad.toml") as error:
        resolve("model", ["--tag", "bad"])
    assert message in str(error.value)


def test_a_pipeline_is_inherited_through_extends_and_defaults_to_the_five_stages(monkeypatch, tmp_path):
    write_tag(monkeypatch, tmp_path, "base", 'description = "base"\n')
    (tmp_path / "child.toml").write_text('description = "c"\nextends = "base"\n'
                                         'pipeline = ["random_rollouts", "vision", "state_reconstruction --games 3"]\n')
    (tmp_path / "grandchild.toml").write_text('description = "g"\nextends = "child"\n')
    assert tags.pipeline("base") == tuple((stage,) for stage in SETTINGS)
    expected = (("random_rollouts",), ("vision",), ("state_reconstruction", "--games", "3"))
    assert tags.pipeline("child") == tags.pipeline("grandchild") == expected


@pytest.mark.parametrize("pipeline, message", [
    ('["random_rollouts", "modle"]', "pipeline: unknown step 'modle' (known: random_rollouts, vision, model, "
                                     "controller, test, dnc_vs_lstm, state_reconstruction)"),
    ('["model", "random_rollouts"]', "pipeline: the stages must keep their order"),
    ('["model", "model"]', "pipeline: the stages must keep their order"),
    ('["model --epoch 3"]', "pipeline: 'model --epoch 3': a stage takes its settings from the tag's [model] section"),
    ('"model"', "pipeline: expected a list of step names, got 'model'"),
    ('[]', "pipeline: expected a list of step names"),
])
def test_a_bad_pipeline_names_the_file_and_the_step(monkeypatch, tmp_path, pipeline, message):
    write_tag(monkeypatch, tmp_path, "bad", f'description = "bad"\npipeline = {pipeline}\n')
    with pytest.raises(UserError) as error:
        tags.pipeline("bad")
    assert str(error.value).startswith(f"{tmp_path / 'bad.toml'}: {message}") and "\n" not in str(error.value)


def test_unknown_tag_lists_the_known_ones():
    with pytest.raises(UserError, match=r"--tag dtc/mdn-gru: unknown tag \(known: dtc/mdn-dnc"):
        resolve("model", ["--tag", "dtc/mdn-gru"])


def test_a_tag_cannot_escape_the_tag_folder():
    with pytest.raises(UserError, match="unknown tag"):
        resolve("model", ["--tag", "../../pyproject"])


@pytest.mark.parametrize("argv, message", [
    (["--model_type", "gru"], "--model_type: expected one of lstm, dnc, got 'gru'"),
    (["--hidden_dim", "0"], "--hidden_dim: expected a value >= 1, got 0"),
    (["--game", "Pong"], "--game Pong: unknown game"),
])
def test_bad_flag_values_name_the_flag(argv, message):
    with pytest.raises(USER_ERRORS, match=message):  # a bad game is the games' own GameError
        resolve("model", argv)


@pytest.mark.parametrize("stage, argv, message", [
    ("controller", ["--done_threshold", "nan"], "--done_threshold: expected a finite number, got nan"),
    ("controller", ["--done_threshold", "1.5"], "--done_threshold: expected a value <= 1.0, got 1.5"),
    ("controller", ["--temperature", "nan"], "--temperature: expected a finite number, got nan"),
    ("controller", ["--temperature", "0"], "--temperature: expected a value > 0.0, got 0.0"),
    ("controller", ["--sigma_init", "nan"], "--sigma_init: expected a finite number, got nan"),
    ("controller", ["--sigma_init", "inf"], "--sigma_init: expected a finite number, got inf"),
    ("controller", ["--sigma_init", "0"], "--sigma_init: expected a value > 0.0, got 0.0"),
    ("controller", ["--mu", "0"], "--mu: expected a value > 0.0, got 0.0"),
    ("controller", ["--mu", "1.5"], r"--mu: expected a share in \(0, 1\) .* or a count in \[1, 64\], got 1.5"),
    ("controller", ["--mu", "0.01", "--lambda_", "8"], "--mu: expected a share in .* selects at least one"),
    ("controller", ["--target_cumulative_reward", "inf"], "--target_cumulative_reward: expected a finite number"),
    ("controller", ["--curriculum", "0,5"], "--curriculum: START must be at least 1 step, got 0"),
    ("controller", ["--curriculum", "50,-5"], "--curriculum: expected a value >= 0, got"),
    ("controller", ["--cluster", "foo://bar"], "--cluster: expected tcp://HOST:PORT .* got 'foo://bar'"),
    ("controller", ["--cluster", "local:0"], "--cluster: expected .* local:N with N >= 1 workers, got 'local:0'"),
    ("controller", ["--straggler_timeout", "nan"], "--straggler_timeout: expected a finite number"),
    ("model", ["--learning_rate", "nan"], "--learning_rate: expected a finite number, got nan"),
    ("model", ["--learning_rate", "0"], "--learning_rate: expected a value > 0.0, got 0.0"),
    ("model", ["--validation_fraction", "1.0"], "--validation_fraction: expected a value < 1.0, got 1.0"),
    ("model", ["--validation_fraction", "2.0"], "--validation_fraction: expected a value < 1.0, got 2.0"),
    ("model", ["--done_pos_weight", "0"], "--done_pos_weight: expected a value > 0.0, got 0.0"),
    ("model", ["--sample_temperature", "-1"], "--sample_temperature: expected a value > 0.0"),
    ("vision", ["--hidden_dims", "512,0"], r"--hidden_dims: expected a value >= 1, got \(512, 0\)"),
    ("vision", ["--kl_tolerance", "nan"], "--kl_tolerance: expected a finite number, got nan"),
    ("random_rollouts", ["--repeat_probability", "1.5"], "--repeat_probability: expected a value <= 1.0, got 1.5"),
    ("random_rollouts", ["--repeat_probability", "nan"], "--repeat_probability: expected a finite number"),
    ("random_rollouts", ["--frame_resize", "100000"], "--frame_resize: expected a value <= 1024"),
    ("test", ["--experiment_name", "../../x"], "--experiment_name: '../../x' is not a plain folder name"),
    ("test", ["--experiment_name", "/x"], "--experiment_name: '/x' is not a plain folder name"),
    ("test", ["--experiment_name", ".hidden"], "--experiment_name: '.hidden' is not a plain folder name"),
    ("vision", ["--rollouts_from", "../other"], "--rollouts_from: '../other' is not a plain folder name"),
    ("model", ["--vision_from", "/abs"], "--vision_from: '/abs' is not a plain folder name"),
    ("controller", ["--model_from", "a/../../b"], "--model_from: 'a/../../b' is not a plain folder name"),
    ("model", ["--resume_from", "/no/such/snapshot.npz"], "--resume_from: /no/such/snapshot.npz: no readable"),
])
def test_values_outside_their_range_are_refused_naming_the_flag(stage, argv, message):
    with pytest.raises(UserError, match=message):
        resolve(stage, argv)


def test_a_tags_spelling_of_a_folder_name_maps_to_its_folder():
    assert resolve("vision", ["--rollouts_from", "dtc-quick/mdn-lstm"]).rollouts_from == "dtc-quick-mdn-lstm"
    assert resolve("vision", ["--tag", "dtc/mdn-lstm"]).experiment_name == "dtc-mdn-lstm"


def test_a_bad_value_from_a_tag_file_names_the_file_and_key(tmp_path):
    (tmp_path / "mine.toml").write_text('description = "x"\nextends = "smoke/DoomTakeCover"\n[common]\n'
                                        'experiment_name = { value = "../../escape", source = "x" }\n')
    with pytest.raises(UserError, match=r"mine.toml \[common\] experiment_name: '../../escape' is not a plain"):
        resolve("vision", ["--tag", str(tmp_path / "mine.toml")])
    (tmp_path / "mine.toml").write_text('description = "x"\nextends = "smoke/DoomTakeCover"\n[controller]\n'
                                        'mu = { value = 1.5, source = "x" }\n')
    with pytest.raises(UserError, match=r"mine.toml \[controller\] mu: expected a share"):
        resolve("controller", ["--tag", str(tmp_path / "mine.toml")])
    settings = resolve("controller", ["--tag", str(tmp_path / "mine.toml"), "--mu", "0.5"])  # the flag wins
    assert settings.mu == 0.5 and settings.experiment_name == "mine"


def test_unparsable_flags_exit_2(capsys):
    with pytest.raises(SystemExit) as exit_:
        resolve("model", ["--hidden_dim", "many"])
    assert exit_.value.code == 2
    assert "expected an integer, got 'many'" in capsys.readouterr().err


def test_flags_parse_their_types():
    settings = resolve("controller", ["--curriculum", "50,5", "--target_cumulative_reward", "none",
                                      "--lambda_", "8", "--in_dream", "--game", "DoomTakeCover-v0"])
    assert settings.curriculum == (50, 5) and settings.target_cumulative_reward is None
    assert settings.lambda_ == 8 and settings.in_dream and settings.game == "DoomTakeCover"
    assert resolve("vision", ["--hidden_dims", "2048,1024"]).hidden_dims == (2048, 1024)


def test_identity_leaves_out_run_time_settings():
    a = resolve("random_rollouts", ["--cores", "1", "--num_rollouts", "5"])
    b = resolve("random_rollouts", ["--cores", "2", "--num_rollouts", "9", "--data_dir", "x"])
    assert identity(a) == identity(b)
    assert identity(a) != identity(resolve("random_rollouts", ["--seed", "1"]))


def test_a_setting_missing_from_an_older_record_counts_as_its_default(tmp_path):
    from worldmodels.core.artefacts import write_json
    from worldmodels.core.layout import prepare_stage, recorded_settings_agree, stage_dir
    from worldmodels.core.settings import to_dict

    def record_without_length_pool(argv):
        settings = resolve("model", ["--data_dir", str(tmp_path), *argv])
        recorded = {k: v for k, v in to_dict(settings).items() if k != "length_pool"}
        stage_dir(settings, "model").mkdir(parents=True, exist_ok=True)
        write_json(stage_dir(settings, "model") / "settings.json", recorded)
        return settings

    assert recorded_settings_agree(record_without_length_pool([]), "model")
    prepare_stage(record_without_length_pool([]), "model")  # resumes
    pooled = record_without_length_pool(["--length_pool", "16"])
    assert not recorded_settings_agree(pooled, "model")
    with pytest.raises(UserError, match="--length_pool 0 there, 16 here"):
        prepare_stage(pooled, "model")


def test_help_documents_every_flag_with_default_and_source():
    out = subprocess.run([sys.executable, "random_rollouts.py", "--help"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    for f in dataclasses.fields(RolloutSettings):
        assert f"--{f.name}" in out
    flat = " ".join(out.split())  # argparse wraps lines
    assert "number of rollouts (episodes) to collect (default: 10000; thesis 3.1.1; valid: >= 1)" in flat
    assert "(default: 0.9; thesis 3.1.1, Algorithm 1; valid: >= 0.0, <= 1.0)" in flat  # the valid range


def test_tags_command_lists_and_shows():
    listing = subprocess.run([sys.executable, "-m", "worldmodels.tags"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout
    assert all(name in listing for name in THESIS_TAGS)
    shown = subprocess.run([sys.executable, "-m", "worldmodels.tags", "dtc/mdn-dnc"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout
    assert "Table 4.7" in shown and "memory_slots" in shown
    bad = subprocess.run([sys.executable, "-m", "worldmodels.tags", "nope"], cwd=ROOT, capture_output=True,
                         text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--tag nope: unknown tag" in bad.stderr


def test_a_closed_output_pipe_ends_the_listing_quietly():
    import subprocess
    import sys

    listing = subprocess.Popen([sys.executable, "-m", "worldmodels.tags"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, cwd=str(ROOT))
    assert listing.stdout.readline()  # the first line, then the reader leaves (`| head -1`)
    listing.stdout.close()
    assert "Traceback" not in listing.stderr.read().decode()
    assert listing.wait() in (1, -13)  # quiet exit 1, or SIGPIPE on a line already buffered


def test_gpu_without_cuda_is_one_line_on_stderr_once_per_process(capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(devices, "_warned_no_cuda", False)  # as in a fresh process
    # the Vision and the Model of one `python -m worldmodels.run` each ask for the device
    assert torch_device(True).type == "cpu" and torch_device(False).type == "cpu"
    assert torch_device(True).type == "cpu"
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == "warning: --gpu given but CUDA is not available; using the CPU\n"
