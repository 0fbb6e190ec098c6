"""`python -m worldmodels.compare`: runs over seeds and their report, end to end on the smoke tag."""

import json
import math
import re

import pytest

from worldmodels import compare
from worldmodels.core.errors import UserError

TAG_A = """description = "smoke Take Cover with episodes long enough to differ"
extends = "smoke/DoomTakeCover"

[test]
max_episode_steps = { value = 120, source = "test" }
rollouts = { value = 3, source = "test" }
"""
TAG_B = """description = "the same with another controller start"
extends = "LONG"

[controller]
sigma_init = { value = 0.5, source = "test" }
"""
STAGE_RAN = re.compile(r"^\[[\w ]+\] \w+\.py --tag", re.MULTILINE)


def finite_numbers(obj):
    if isinstance(obj, dict):
        return all(finite_numbers(v) for k, v in obj.items() if not k.startswith("welch") or obj.get("against"))
    if isinstance(obj, list):
        return all(finite_numbers(v) for v in obj)
    return not isinstance(obj, float) or math.isfinite(obj)


@pytest.fixture(scope="module")
def tag_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tags")
    a, b = folder / "long.toml", folder / "other.toml"
    a.write_text(TAG_A)
    b.write_text(TAG_B.replace("LONG", str(a)))
    return str(a), str(b)


def test_two_tags_over_two_seeds_make_a_report_and_a_second_call_runs_nothing(tag_files, tmp_path, capsys):
    argv = [*tag_files, "--seeds", "0", "1", "--data_dir", str(tmp_path), "--cores", "1", "--name", "r"]
    report = compare.main(argv)
    first = capsys.readouterr().out
    assert len(STAGE_RAN.findall(first)) == 2 * 2 * 6  # five stages (the test twice: the random agent) x 2 x 2
    folder = tmp_path / "reports" / "r"
    for name in ("report.md", "report.json", "test_means.png", "controller.png", "model.png"):
        assert (folder / name).stat().st_size > 0, name
    saved = json.loads((folder / "report.json").read_text())
    assert [t["seeds"] for t in saved["tags"]] == [2, 2]
    assert [[s["seed"] for s in t["per_seed"]] for t in saved["tags"]] == [[0, 1], [0, 1]]
    assert all(s["episodes"] == 3 and len(s["rewards"]) == 3 for t in saved["tags"] for s in t["per_seed"])
    assert finite_numbers(saved), saved
    (comparison,) = saved["comparisons"]
    a, b = saved["tags"]
    assert comparison["difference"] == pytest.approx(b["mean"] - a["mean"])
    assert comparison["low"] <= comparison["difference"] <= comparison["high"]
    for t in saved["tags"]:
        assert t["mean"] == pytest.approx(sum(s["mean"] for s in t["per_seed"]) / 2)
        assert t["low"] <= t["mean"] <= t["high"]
        for s in t["per_seed"]:
            assert s["mean"] == pytest.approx(sum(s["rewards"]) / 3)
            assert all((folder / gif).exists() for gif in s["gifs"]) and s["gifs"]
    assert "seed1" in a["per_seed"][1]["folder"]
    text = (folder / "report.md").read_text()
    assert "Welch" in text and "three seeds or fewer" in text and "[95% bootstrap]" in text

    again = compare.main(argv)
    assert not STAGE_RAN.findall(capsys.readouterr().out)  # every stage complete: nothing ran
    assert json.dumps(again, sort_keys=True) == json.dumps(report, sort_keys=True)


def test_shared_stages_come_from_the_first_seed(tag_files, tmp_path):
    report = compare.main([tag_files[0], "--seeds", "3", "4", "--share", "random_rollouts,vision",
                           "--data_dir", str(tmp_path), "--cores", "1"])
    seed3, seed4 = (tmp_path / "DoomTakeCover" / f"long-seed{s}" for s in (3, 4))
    assert (seed3 / "random_rollouts").is_dir() and (seed3 / "vision").is_dir()
    assert not (seed4 / "random_rollouts").exists() and not (seed4 / "vision").exists()
    assert (seed4 / "model" / "model.npz").exists() and (seed4 / "test" / "results.npz").exists()
    assert report["share"] == ["random_rollouts", "vision"]
    text = (tmp_path / "reports" / "long" / "report.md").read_text()
    assert "shares the first seed's random_rollouts, vision" in text


def test_a_tag_reading_another_tags_stages_reads_that_tags_run_of_the_same_seed():
    lstm, dnc = (compare.plan(t, [0, 2], (), ["--data_dir", "d"]) for t in ("dtc-quick/mdn-lstm", "dtc-quick/mdn-dnc"))
    assert "--rollouts_from" not in lstm[1].flags
    flags = dict(zip(dnc[1].flags[::2], dnc[1].flags[1::2], strict=False))
    assert flags["--experiment_name"] == "dtc-quick-mdn-dnc-seed2" and flags["--seed"] == "2"
    assert flags["--rollouts_from"] == flags["--vision_from"] == "dtc-quick-mdn-lstm-seed2"
    shared = compare.plan("dtc-quick/mdn-dnc", [0, 2], ("vision",), [])
    assert list(shared[1].flags)[-2:] == ["--vision_from", "dtc-quick-mdn-lstm-seed0"] and shared[1].skip == ("vision",)


def test_bad_requests_are_one_line_errors(tmp_path, tag_files):
    with pytest.raises(SystemExit):
        compare.main(["smoke/DoomTakeCover", "--share", "model"])
    with pytest.raises(SystemExit):
        compare.main(["smoke/DoomTakeCover", "--seeds", "1", "1"])
    with pytest.raises(UserError, match="--name: '../up' is not a plain folder name"):
        compare.main(["smoke/DoomTakeCover", "--name", "../up", "--data_dir", str(tmp_path)])
    with pytest.raises(UserError, match="unknown|no tag|not found"):
        compare.main(["no/such-tag", "--data_dir", str(tmp_path)])
    with pytest.raises(UserError, match=r"results\.npz: not found; run the comparison without --no_run"):
        compare.main([tag_files[0], "--seeds", "7", "--no_run", "--data_dir", str(tmp_path)])
    with pytest.raises(UserError, match="no test stage and no evaluation a comparison reads"):
        compare.execute(compare.plan("ptc-quick/mdn-lstm", [0], (), ["--data_dir", str(tmp_path)])[0])


def test_the_dnc_vs_lstm_test_over_seeds_reads_the_twins_model_of_the_same_seed(tmp_path, capsys):
    argv = ["smoke/no-vision/model-dnc", "--seeds", "0", "1", "--data_dir", str(tmp_path), "--cores", "1"]
    report = compare.main(argv)
    assert "--lstm_from smoke-no-vision-model-lstm-seed1" in capsys.readouterr().out
    game = tmp_path / "PommeTeamCompetition"
    for seed in (0, 1):
        assert (game / f"smoke-no-vision-model-lstm-seed{seed}" / "model" / "model.npz").exists()  # the twin's
        assert (game / f"smoke-no-vision-model-lstm-seed{seed}" / "random_rollouts").is_dir()  # shared by both
        assert (game / f"smoke-no-vision-model-dnc-seed{seed}" / "model" / "model.npz").exists()
    (evaluation,) = report["evaluations"]
    assert report["tags"] == [] and evaluation["seeds"] == 2
    for s in evaluation["per_seed"]:
        test = game / f"smoke-no-vision-model-dnc-seed{s['seed']}" / "test"
        saved = json.loads((test / "dnc_vs_lstm.json").read_text())
        assert s["shares"] == saved["shares"] and saved["settings"]["seed"] == s["seed"]
        assert saved["models"]["lstm"].endswith(f"smoke-no-vision-model-lstm-seed{s['seed']}/model/model.npz")
    for part, row in evaluation["parts"].items():
        shares = {k: [s["shares"][k][part] for s in evaluation["per_seed"]] for k in ("lstm", "dnc")}
        assert row["lstm"]["estimate"] == pytest.approx(sum(shares["lstm"]) / 2)
        assert row["dnc_minus_lstm"]["estimate"] == pytest.approx((sum(shares["dnc"]) - sum(shares["lstm"])) / 2)
    folder = tmp_path / "reports" / "smoke-no-vision-model-dnc"
    assert "dnc-vs-lstm test" in (folder / "report.md").read_text() and (folder / "model.png").exists()
    compare.main(argv)
    assert not STAGE_RAN.findall(capsys.readouterr().out)
