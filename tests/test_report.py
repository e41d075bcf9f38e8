"""The reproduction report (atomlib.report): claims judged against small metrics dicts, missing metrics, seeds,
what moved since the committed metrics, and the files it writes."""

import json
import subprocess
from dataclasses import replace

import pandas as pd
import pytest

from atomlib import report
from atomlib.report import CLAIMS, Claim

SUCCESS = Claim("baseline success, tip 1", 0.92, "%", "baseline.baseline_success.tip1", 0.06, "fig2de",
                seeds="baseline.per_seed.baseline_success.tip1", reason="calibration")


def one(metrics, claim=SUCCESS):
    (row,) = report.evaluate(metrics, [claim])
    return row


def test_a_value_within_tolerance_agrees_and_one_outside_differs_with_its_reason():
    assert one({"baseline": {"baseline_success": {"tip1": 0.95}}}).verdict == "agrees"
    row = one({"baseline": {"baseline_success": {"tip1": 0.80}}})
    assert row.verdict == "differs" and row.why == report.REASONS["calibration"]
    assert "differs: the simulated tips are calibrated" in report.render_markdown([row])


def test_a_missing_metric_is_not_measured_not_an_error():
    for metrics in ({}, {"baseline": {}}, {"baseline": {"baseline_success": "n/a"}},
                    {"baseline": {"baseline_success": {"tip1": None}}}):
        row = one(metrics)
        assert row.verdict == "not measured" and row.value is None and "baseline.baseline_success.tip1" in row.why
    rows = report.evaluate({})  # the whole table on no metrics at all
    assert len(rows) == len(CLAIMS) and {r.verdict for r in rows} == {"not measured"}
    assert "not measured" in report.render_html(rows)


def test_several_seeds_give_their_mean_and_a_95_percent_interval():
    row = one({"baseline": {"baseline_success": {"tip1": 0.5},  # the mean of the seeds wins over the scalar
                            "per_seed": {"baseline_success": {"tip1": [0.90, 0.92, 0.94]}}}})
    assert row.value == pytest.approx(0.92) and row.n_seeds == 3 and row.verdict == "agrees"
    lo, hi = row.interval
    # t(0.975, 2) = 4.303; std 0.02; half width 4.303 * 0.02 / sqrt(3)
    assert hi - row.value == pytest.approx(4.303 * 0.02 / 3**0.5, rel=1e-3) and lo < row.value < hi
    assert "3 seeds" in report.render_markdown([row])
    near_one = one({"baseline": {"per_seed": {"baseline_success": {"tip1": [0.90, 1.0]}}}})
    assert near_one.interval[1] == 1.0 and near_one.interval[0] >= 0.0  # a success rate's interval stays in [0, 1]
    single = one({"baseline": {"baseline_success": {"tip1": 0.92}}})
    assert single.interval is None and single.n_seeds == 1 and "(1 seed)" in report.render_markdown([single])


def test_bounds_differences_and_claims_without_a_paper_number():
    at_least = Claim("rl", 0.95, "%", "b.rl", 0.0, "", kind="at_least")
    assert one({"b": {"rl": 0.95}}, at_least).verdict == "agrees"
    assert one({"b": {"rl": 0.94}}, at_least).verdict == "differs"
    at_most = Claim("adapt", 300, "episodes", "r.adapt", 200, "", kind="at_most")
    assert [one({"r": {"adapt": v}}, at_most).verdict for v in (500, 501)] == ["agrees", "differs"]
    diff = Claim("overshoot", 0.0, "nm", "s.alt", 0.0, "", kind="at_least", minus="s.eq1")
    assert one({"s": {"alt": 0.01, "eq1": -0.02}}, diff).value == pytest.approx(0.03)
    assert one({"s": {"alt": 0.01}}, diff).verdict == "not measured"
    # a difference per seed (paired), its mean and interval over the seeds
    paired = Claim("overshoot", 0.0, "nm", "s.alt", 0.0, "", kind="at_least", minus="s.eq1", seeds="s.alt_seeds",
                   minus_seeds="s.eq1_seeds")
    row = one({"s": {"alt": 0.01, "eq1": -0.02, "alt_seeds": [0.01, 0.02, 0.0], "eq1_seeds": [-0.02, -0.01, 0.03]}},
              paired)
    assert row.value == pytest.approx(0.01) and row.n_seeds == 3 and row.interval[0] < 0.01 < row.interval[1]
    assert one({"s": {"alt": 0.01, "eq1": -0.02, "alt_seeds": [0.01], "eq1_seeds": [0.0, 0.1]}}, paired).value \
        == pytest.approx(0.03)  # lists of other lengths: not paired, the single values
    info = Claim("extra", None, "%", "k.x", 0.0, "", kind="no_paper_value", beyond_paper=True)
    assert one({"k": {"x": 0.5}}, info).verdict == "no paper value"
    with pytest.raises(ValueError, match="kind 'roughly'"):
        report.evaluate({}, [Claim("bad", 1.0, "", "a.b", 0.1, "", kind="roughly")])


def test_rows_say_whether_the_published_dataset_stood_behind_them():
    from_ingest = Claim("best", 1.0, "%", "train.best100_success", 0.02, "", source="ingest")
    train = {"best100_success": 1.0}
    assert one({"ingest": {"source": "published"}, "train": train}, from_ingest).data == "published dataset"
    assert one({"ingest": {"source": "simulator"}, "train": train}, from_ingest).data == "simulator"
    assert one({"ingest": {"source": "published"}, "baseline": {"baseline_success": {"tip1": 0.9}}}).data == "simulator"


def test_the_summary_counts_the_paper_claims_apart_from_the_rows_beyond_it():
    extra = Claim("zero-shot", None, "%", "zero_shot.success", 0.0, "", kind="no_paper_value", beyond_paper=True)
    rows = report.evaluate({"baseline": {"baseline_success": {"tip1": 0.92}}}, [SUCCESS, SUCCESS, extra])
    assert report.verdict_counts(rows) == {"claims": 2, "agrees": 2, "differs": 0, "not_measured": 0,
                                           "no_paper_value": 0, "beyond_paper": 1}
    assert report.summary_line(rows).startswith("Claims: 2 of the paper — 2 agree, 0 differ, 0 not measured;")
    assert "not yet measured" in report.render_markdown(rows)


def test_every_claim_names_a_known_kind_reason_and_source():
    for c in CLAIMS:
        assert c.kind in report.KINDS and (not c.reason or c.reason in report.REASONS), c.name
        assert not c.full_budget_reason or c.full_budget_reason in report.REASONS, c.name
        assert c.source in ("ingest", "simulator") and (c.paper is None) == (c.kind == "no_paper_value"), c.name
    assert len({c.name for c in CLAIMS}) == len(CLAIMS)


def test_learning_episodes_from_the_training_curve():
    # 300 episodes: tip1 until 200, tip2 after; success 0 for the first 50 episodes, then all successes
    success = [0.0] * 50 + [1.0] * 250
    curve = pd.DataFrame({"episode": range(300), "rolling_success": pd.Series(success).rolling(100, 1).mean()})
    out = report.learning_episodes(curve, "0:tip1,200:tip2")
    assert out["episodes_to_learn"] == 150  # the first full window of successes ends at episode 149
    assert out["episodes_to_adapt"] == {"tip2": 100}  # a window wholly on tip2
    never = report.learning_episodes(curve.assign(rolling_success=0.5), "0:tip1,200:tip2")
    assert never["episodes_to_learn"] is None and never["episodes_to_adapt"] == {"tip2": None}


def test_compare_metrics_lists_what_moved_beyond_the_tolerance():
    old = {"train": {"a": 1.0, "b": {"c": 2.0}, "gone": 3, "s": "x", "l": [1, 2]}}
    new = {"train": {"a": 1.0 + 1e-9, "b": {"c": 2.1}, "s": "x", "l": [1, 2], "added": 4}}
    assert report.compare_metrics(new, old) == ["train.added: new (4)", "train.b.c: 2.0 → 2.1",
                                                "train.gone: gone (was 3)"]
    assert report.compare_metrics(new, None) is None
    assert report.compare_metrics(old, old) == []


def test_committed_metrics_read_from_git(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "metrics").mkdir()
    (tmp_path / "metrics" / "train.json").write_text(json.dumps({"best100_success": 0.9}))
    git("add", "metrics/train.json")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "metrics")
    got = report.committed_metrics(["train", "baseline"], root=tmp_path)
    assert got == {"train": {"best100_success": 0.9}}  # baseline was never committed
    assert report.committed_metrics(["train"], ref="no-such-ref", root=tmp_path) is None
    with pytest.raises(ValueError, match="not a git revision"):
        report.committed_metrics(["train"], ref="--output=/tmp/x", root=tmp_path)


def test_write_report_writes_markdown_and_html_with_figure_links(tmp_path):
    rows = report.evaluate({"baseline": {"baseline_success": {"tip1": 0.5}}}, [SUCCESS])
    md, page = report.write_report(rows, ["baseline.baseline_success.tip1: 0.9 → 0.5"], tmp_path, "budget ci")
    text = md.read_text()
    assert "| baseline success, tip 1 | 92.0 % | 50.0 % (1 seed) | ± 6 pp | differs:" in text
    assert "[fig2de](../figures/fig2de.png)" in text and "- baseline.baseline_success.tip1: 0.9 → 0.5" in text
    body = page.read_text()
    assert "<img src='../figures/fig2de.png'" in body and "class='differs'" in body and "budget ci" in body


def test_a_shorter_run_than_the_papers_is_named_as_the_reason_only_when_it_was_shorter():
    co = Claim("co", 1.0, "%", "s.co.success", 0.05, "", reason="short_budget", episodes="s.co.episodes",
               paper_episodes=2000)
    short = one({"s": {"co": {"success": 0.9, "episodes": 1000}}}, co)
    assert short.verdict == "differs" and "trained 1000 episodes where the paper trained 2000" in short.why
    full = one({"s": {"co": {"success": 0.9, "episodes": 2000}}}, co)
    assert full.verdict == "differs" and full.why == "no known reason: worth a look"
    known = replace(co, full_budget_reason="co_close_plateau")
    full = one({"s": {"co": {"success": 0.9, "episodes": 2000}}}, known)
    assert full.why == report.REASONS["co_close_plateau"]
    assert "trained 1000 episodes" in one({"s": {"co": {"success": 0.9, "episodes": 1000}}}, known).why


def test_a_ci_budget_run_names_its_budget_as_the_reason():
    row = one({"baseline": {"budget": "ci", "baseline_success": {"tip1": 0.5}}})
    assert row.verdict == "differs" and row.why == report.REASONS["ci_budget"]
    derived = Claim("learn", 2000, "episodes", "report.episodes_to_learn", 500, "", reason="sim_learns_fast")
    assert one({"train": {"budget": "ci"}, "report": {"episodes_to_learn": 30}}, derived).why.startswith("a CI-budget")


def test_seeds_of_simulated_runs_stand_behind_a_value_only_where_the_simulator_does():
    best = Claim("best", 1.0, "%", "train.best100_success", 0.02, "", source="ingest",
                 seeds="train.per_seed.best100_success")
    train = {"best100_success": 0.99, "per_seed": {"best100_success": [0.97, 0.98, None]}}
    simulated = one({"ingest": {"source": "simulator"}, "train": train}, best)
    # a seed without a value is left out of the mean, and the row says so
    assert simulated.value == pytest.approx(0.975) and simulated.n_seeds == 2 and simulated.seeds_without == 1
    assert "2 of 3 seeds)" in report.render_markdown([simulated])
    learn = Claim("learn", 2000, "episodes", "report.episodes_to_learn", 500, "", seeds="train.per_seed.learn")
    lone = one({"train": {"per_seed": {"learn": [None, 300, None]}}, "report": {"episodes_to_learn": None}}, learn)
    assert lone.value == 300 and "300 (1 of 3 seeds)" in report.render_markdown([lone])
    never = one({"train": {"per_seed": {"learn": [None, None]}}, "report": {"episodes_to_learn": None}}, learn)
    assert never.verdict == "not measured" and never.seeds_without == 0
    published = one({"ingest": {"source": "published"}, "train": train}, best)
    assert published.value == 0.99 and published.n_seeds == 1 and published.interval is None


def test_every_seeded_train_and_classifier_claim_reads_a_per_seed_list():
    for c in CLAIMS:
        stem = c.metric.split(".")[0]
        if stem in ("train", "classifier", "baseline") or c.metric.startswith("report."):
            assert c.seeds is not None and ".per_seed." in c.seeds, c.name


def test_scans_saved_per_seed_derived_from_the_train_seeds():
    out = report.derived_metrics({"train": {"scans_per_manipulation": 0.6,
                                            "per_seed": {"scans_per_manipulation": [0.6, 0.7, None]}}}, None, None)
    assert out["scans_saved"] == pytest.approx(0.4)
    assert out["per_seed"]["scans_saved"] == pytest.approx([0.4, 0.3, None])


def test_metrics_tables_print_one_short_table_per_file():
    shown = {"": {"data": {"metrics/a.json": {"data": {"x": {"y": 0.123456789}, "n": 3, "per_seed": {"x": [1, 2]}}},
                           "metrics/b.json": {"error": {"type": "FileNotFoundError"}}}}}
    text = report.metrics_tables(shown)
    lines = text.splitlines()
    assert lines[0] == "metrics/a.json" and lines[1].split() == ["metric", "value"]
    assert lines[2].split() == ["x.y", "0.12346"] and lines[3].split() == ["n", "3"]
    assert "per_seed" not in text and "metrics/b.json: " in text


def test_the_kagome_rows_read_the_builds_per_seed():
    """The stage's metrics (atomlib.pipeline.kagome) feed the kagome rows: the paper's 66 manipulations and the
    rows beyond the paper, each a mean with its interval over the seeds."""
    from atomlib.pipeline.kagome import build_record, kagome_metrics

    def summary(seed, manipulations, strays):
        return {"seed": seed, "atoms": 42, "manipulations": manipulations, "scans": manipulations + 2,
                "placed_fraction": 1.0, "on_design_site_fraction": 1.0, "moves_lower_bound": 44,
                "parking_lower_bound": 1, "one_move_lower_bound": 40, "stray_adatoms_near_footprint": strays}

    builds = [build_record(summary(s, m, k), 0.1, 0.9) for s, m, k in ((0, 46, 0), (1, 53, 0), (2, 48, 1))]
    metrics = {"kagome": kagome_metrics(builds, budget="full", design="kagome42", agent="a", agent_choice="train",
                                        manipulation_min=0.1, scan_min=0.9)}
    rows = {r.claim.name: r for r in report.evaluate(metrics) if r.claim.metric.startswith("kagome.")}
    assert rows["kagome lattice: manipulations"].value == pytest.approx(49.0)
    assert rows["kagome lattice: manipulations"].verdict == "agrees" and rows["kagome lattice: manipulations"].n_seeds == 3
    assert rows["kagome lattice: atoms placed"].verdict == "agrees"
    ratio = next(r for n, r in rows.items() if "over the lower bound" in n)
    assert ratio.value == pytest.approx((46 + 53 + 48) / 3 / 40) and ratio.interval is not None
    minutes = next(r for n, r in rows.items() if "per correctly placed atom" in n)
    assert minutes.value == pytest.approx(sum(0.1 * m + 0.9 * (m + 2) for m in (46, 53, 48)) / 3 / 42)
    assert "min" in report.render_markdown([minutes])
    strays = next(r for n, r in rows.items() if "stray adatoms" in n)
    assert strays.value == pytest.approx(1 / 3) and strays.claim.beyond_paper
    assert all(r.verdict != "not measured" for r in rows.values())


def test_the_pretrained_agents_rows_read_the_pretrain_metrics_and_name_the_worst_tip():
    from atomlib.report import CLAIMS, evaluate, render_markdown

    ours = [c for c in CLAIMS if c.metric.startswith("pretrain.")]
    assert [c.name.split(":")[0] for c in ours] == ["pretrained agent zero-shot", "pretrained agent fine-tuned online"]
    rows = {r.claim.name: r for r in evaluate({}, ours)}
    assert all(r.verdict == "not measured" for r in rows.values())
    summary = {"unseen": {"zero_shot_gap": {"success": -0.02}, "finetuned_gap": {"success": -0.005}}}
    pooled = {"zero_shot_text": "30 unseen tips over 3 seed(s): within 3 pts of tuned on 20; worst prior:1007 (seed 1)",
              "finetuned_text": "after 50 online episodes, of 30 unseen tips: success within 1 pt on 12"}
    metrics = {"pretrain": {"summary": summary, "over_seeds": pooled,
                            "per_seed": {"zero_shot_gap": [-0.02, -0.015, -0.025], "finetuned_gap": [-0.005] * 3}}}
    rows = evaluate(metrics, ours)
    assert [r.value for r in rows] == pytest.approx([-0.02, -0.005])
    assert rows[0].n_seeds == 3 and rows[0].interval is not None
    assert rows[0].interval[1] < 0  # a difference in points: its interval is not clipped to [0, 100 %] as a rate's
    assert all(r.verdict == "no paper value" and r.claim.beyond_paper for r in rows)
    md = render_markdown(rows)
    assert "| -2.0 pp (95 % CI -3.2 pp – -0.8 pp, 3 seeds)" in md  # signed points, the interval unclipped
    assert "3 seeds); 30 unseen tips over 3 seed(s): within 3 pts of tuned on 20; worst prior:1007 (seed 1)" in md
    assert "of 30 unseen tips: success within 1 pt on 12" in md and "fig_pretrain_unseen_tips" in md
