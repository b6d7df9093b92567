"""Multi-window cases end to end on real Bandai clips: sequence test sets, the add-on's sampler over every window,
the split Err/Moved columns, root drift and left/right, with a real (untrained) evaluator and numpy "models"
whose behaviour is known (copy the source; drift the root)."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

from models.eval import multiwindow as MW  # noqa: E402
from tests.eval.conftest import copy_source_networks  # noqa: E402


@pytest.fixture(scope="module")
def evaluator():
    from models.evaluator import EvaluatorConfig, RetrievalEvaluator

    torch.manual_seed(0)
    return RetrievalEvaluator(EvaluatorConfig(d_model=32, n_layers=1, latent=16))


@pytest.fixture(scope="module")
def embed():
    rng = np.random.default_rng(0)
    table: dict = {}

    def fn(texts):
        for t in texts:
            table.setdefault(t, rng.standard_normal(384).astype(np.float32))
        return np.stack([table[t] for t in texts])
    return fn


@pytest.fixture(scope="module")
def sets(small_corpus, embed):
    return MW.load_sequence_sets(embed, 32, windows=3, tasks=("body_part", "adjust"), split="test",
                                 corpus=small_corpus)


def test_sequence_frames():
    assert [MW.sequence_frames(k) for k in (1, 2, 3, 4)] == [16, 30, 44, 58]
    with pytest.raises(ValueError):
        MW.sequence_frames(0)


def test_sequence_sets_start_from_the_source(sets):
    for task, s in sets.items():
        assert s.original.shape == s.target.shape == (32, 44, 28, 3) and s.windows == 3
        np.testing.assert_allclose(s.target[:, :2], s.original[:, :2], atol=1e-5)   # the source's context
        assert all("source_context" in d for d in s.detail)
        w0 = s.first_window()
        assert w0.original.shape == (32, 16, 28, 3)
    assert sets["body_part"].regen_keypoints is not None and sets["adjust"].regen_keypoints is None


def test_a_task_s_cases_do_not_depend_on_the_other_tasks_drawn(sets, small_corpus, embed):
    alone = MW.load_sequence_sets(embed, 32, windows=3, tasks=("adjust",), split="test", corpus=small_corpus)
    np.testing.assert_array_equal(alone["adjust"].original, sets["adjust"].original)
    assert alone["adjust"].instruction == sets["adjust"].instruction


def test_scores_of_the_targets_and_of_a_copy(sets, evaluator):
    s = sets["adjust"]
    seq, w0 = MW.score_sequences(evaluator, s, s.target, np.random.default_rng(0))
    assert seq["Err cm"] == 0 and seq["Err root cm"] == 0 and seq["Err pose cm"] == 0
    assert seq["Moved ÷ real"] == pytest.approx(1.0) and w0["Moved ÷ real"] == pytest.approx(1.0)
    assert seq["E2T R@1"] == 100.0 and seq["Root drift cm"] < 1.0
    seq, w0 = MW.score_sequences(evaluator, s, s.original, np.random.default_rng(0))
    assert seq["Moved cm"] == 0 and seq["Moved ÷ real"] == 0 and seq["E2S R@1"] == 100.0
    assert seq["Err cm"] > 0 and seq["Err root cm"] + seq["Err pose cm"] > 0
    assert set(w0) >= {"E2T R@1", "FID", "FS", "Err root cm", "Moved pose cm"}


def test_rows_through_the_sampler(sets, evaluator, shipped_constants):
    """A model that copies its source moves nothing, over all three windows; one that drifts the pelvis moves
    the root, not the pose, and shows as root drift on the adjustments that keep the root."""
    copy = copy_source_networks(shipped_constants)
    s = sets["adjust"]
    rows = MW.evaluate_sequences(evaluator, s, {"full": copy}, runs=2, coordinator_strength=0.0,
                                 methods=("real", "mdm_bp", "no_coord", "full"), log=lambda *_: None)
    status = {r.method: r.status for r in rows.sequence}
    assert status == {"real": "ok", "mdm_bp": "n/a: no body-part mask for this task",
                      "no_coord": "= full (coordinator strength 0)", "full": "ok"}
    full = {r.method: r for r in rows.sequence}["full"].summary
    assert full["Moved cm"][0] < 0.5 and full["Root drift cm"][0] < 0.5
    assert len(rows.per_run["full"]) == 2
    drift = copy_source_networks(shipped_constants, pelvis_drift=0.01)
    rows = MW.evaluate_sequences(evaluator, s, {"full": drift}, runs=1, coordinator_strength=0.0,
                                 methods=("full",), log=lambda *_: None)
    d = rows.sequence[0].summary
    assert d["Moved root cm"][0] > 10 * max(d["Moved pose cm"][0], 0.1)
    from models.eval.measures import keeps_root
    if keeps_root(s.original, s.target, MW.KEEP_ROOT_CM).any():
        assert d["Root drift cm"][0] > 10
    w0 = rows.window0[0].summary
    assert w0["Moved root cm"][0] < d["Moved root cm"][0]     # the drift accumulates over the windows


def test_the_affect_auto_row_holds_what_auto_holds(sets, evaluator, shipped_constants):
    """The Affect = Auto row runs the same model with the parts Auto holds for each case's instruction held to the
    source: a model that only drifts the root drifts in the full row, not in the Auto row when Auto holds the
    root (and legs), and does in the Auto row when Auto frees the whole body. Without a resolver the row is n/a."""
    from motionrefit_addon.core.affect import resolve_affect

    drift = copy_source_networks(shipped_constants, pelvis_drift=0.01)
    s = sets["adjust"]
    arms = lambda text: resolve_affect("both_arms", text)            # noqa: E731  holds legs, root, head/torso
    rows = MW.evaluate_sequences(evaluator, s, {"full": drift}, runs=1, coordinator_strength=0.0,
                                 methods=("full", "auto"), affect=arms, log=lambda *_: None)
    by = {r.method: r for r in rows.sequence}
    assert by["full"].summary["Moved root cm"][0] > 10
    assert by["auto"].summary["Moved root cm"][0] < 1e-3 and by["auto"].summary["Moved cm"][0] < 1e-3
    assert by["auto"].settings["affect"] == "auto" and by["full"].settings["affect"] == "whole_body"
    assert by["auto"].settings["auto_freed"] == {"both arms": len(s)}
    free = lambda text: resolve_affect("whole_body", text)           # noqa: E731  holds nothing
    rows = MW.evaluate_sequences(evaluator, s, {"full": drift}, runs=1, coordinator_strength=0.0,
                                 methods=("full", "auto"), affect=free, log=lambda *_: None)
    full, auto = (r.summary for r in rows.sequence)
    assert auto["Moved root cm"][0] == pytest.approx(full["Moved root cm"][0])
    rows = MW.evaluate_sequences(evaluator, s, {"full": drift}, runs=1, coordinator_strength=0.0,
                                 methods=("auto",), log=lambda *_: None)
    assert rows.sequence[0].status.startswith("n/a")


def test_added_rows_go_into_the_results_in_table_order(sets, evaluator, shipped_constants):
    """``models.eval --add-rows``: new rows join a task's tables (a row of the same method is replaced) and runs."""
    from models.eval.__main__ import merge_rows
    from models.eval.pipeline import to_jsonable
    from motionrefit_addon.core.affect import resolve_affect

    s = sets["adjust"]
    drift = copy_source_networks(shipped_constants, pelvis_drift=0.01)
    first = MW.evaluate_sequences(evaluator, s, {"full": drift}, runs=1, coordinator_strength=0.0,
                                  methods=("real", "full"), log=lambda *_: None)
    issue = {"sequence": {"adjust": {"rows": to_jsonable(first.sequence), "per_run": {
                 m: [q for q, _ in v] for m, v in first.per_run.items()}, "keeps_root_cases": 3}},
             "window0": {"adjust": {"rows": to_jsonable(first.window0)}}}
    arms = lambda text: resolve_affect("both_arms", text)            # noqa: E731
    for _ in range(2):                                                # the second time replaces the first
        added = MW.evaluate_sequences(evaluator, s, {"full": drift}, runs=1, coordinator_strength=0.0,
                                      methods=("auto",), affect=arms, log=lambda *_: None)
        merge_rows(issue, "adjust", added)
    for section in ("sequence", "window0"):
        assert [r["method"] for r in issue[section]["adjust"]["rows"]] == ["real", "full", "auto"]
    assert set(issue["sequence"]["adjust"]["per_run"]) == {"real", "full", "auto"}
    assert issue["sequence"]["adjust"]["keeps_root_cases"] == 3
    assert issue["sequence"]["adjust"]["per_run"]["auto"][0]["Moved root cm"] < 1e-3
    from models.eval.__main__ import check_same_cases
    check_same_cases(issue, "adjust", s)                              # the cases the rows were measured on
    with pytest.raises(SystemExit, match="not those of the results"):
        check_same_cases(issue, "adjust", sets["body_part"])


def test_side_set_and_accuracy(small_corpus, embed, shipped_constants):
    side = MW.load_side_set(embed, 8, windows=3, split="test", corpus=small_corpus)
    assert len(side) == 8 and side.sides and set(side.sides) <= {"left", "right"}
    from models.eval.measures import named_side
    assert [named_side(t) for t in side.instruction] == side.sides
    out = MW.evaluate_sides(side, copy_source_networks(shipped_constants), runs=2, coordinator_strength=0.0)
    assert out["real"] >= 75.0          # the targets move the named arm
    assert out["cases"] == 8 and len(out["edits"]) == 2
    # each case's share over the runs, and their mean is the runs' mean
    assert len(out["per_case"]) == 8 and all(v in (0.0, 50.0, 100.0) for v in out["per_case"])
    assert np.mean(out["per_case"]) == pytest.approx(np.mean(out["edits"]))
    assert out["case_ci95"] == pytest.approx(1.96 * np.std(out["per_case"]) / np.sqrt(8))


def test_sides_only_replaces_the_section_of_the_same_weights_and_refuses_others(tmp_path, small_corpus, embed,
                                                                                 shipped_constants):
    import json

    from models.eval.__main__ import check_same_weights, replace_sides
    from models.eval.results_doc import write_results

    net = copy_source_networks(shipped_constants)
    net.provenance = {"weights": "w", "model_version": "step-1", "step": 1}
    side = MW.load_side_set(embed, 8, windows=3, split="test", corpus=small_corpus)
    out = tmp_path / "results.md"
    old = {"settings": {"runs": 1, "cases": 32, "models": {"full": dict(net.provenance)}},
           "issue11": {"sides": {"edits": [50.0], "real": 100.0, "cases": 32, "left": 16, "right": 16}}}
    out.with_suffix(".json").write_text(json.dumps(old))
    write_results(out, old)
    res = replace_sides(out, check_same_weights(out.with_suffix(".json"), net), net, side, runs=1,
                        coordinator_strength=0.0, command="python -m models.eval --sides-only")
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["issue11"]["sides"]["cases"] == 8 and data["issue11"]["sides"]["edits"] == res["edits"]
    assert data["settings"] == old["settings"]                      # the rest of the results is kept
    text = out.read_text()
    assert "8 held-out body-part cases" in text and "over the cases" in text and "--sides-only" in text
    net.provenance = {"weights": "w", "model_version": "step-2", "step": 2}
    with pytest.raises(SystemExit, match="other weights"):
        check_same_weights(out.with_suffix(".json"), net)
    with pytest.raises(SystemExit, match="does not exist"):
        check_same_weights(tmp_path / "none.json", net)
