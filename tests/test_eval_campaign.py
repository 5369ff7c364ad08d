"""Campaign statistics and plumbing: Wilson intervals against Newcombe's (1998) published
values, percentiles against numpy, the grouped summary on records computed by hand, the
dask adaptor, and one scene end to end through ``run_campaign``."""

from __future__ import annotations

import json
import sys
from concurrent.futures import Future

import numpy as np
import pytest

from proxgate.eval import campaign, stats


@pytest.mark.parametrize("k,n,lo,hi", [
    # Newcombe, Stat. Med. 17 (1998) 857-872, Table II, method 3 (Wilson score)
    (81, 263, 0.2553, 0.3662),
    (15, 148, 0.0624, 0.1605),
    (0, 20, 0.0, 0.1611),
    (1, 29, 0.0061, 0.1718),
])
def test_wilson_matches_newcombe_1998(k, n, lo, hi):
    a, b = stats.wilson(k, n)
    assert a == pytest.approx(lo, abs=1e-4)
    assert b == pytest.approx(hi, abs=1e-4)


def test_wilson_edge_cases():
    assert stats.wilson(0, 0) == (0.0, 1.0)
    assert stats.wilson(20, 20)[1] == 1.0
    with pytest.raises(ValueError):
        stats.wilson(3, 2)


def test_percentile_is_numpys_linear_method():
    rng = np.random.default_rng(1)
    x = rng.normal(size=37).tolist()
    for q in (0, 5, 25, 50, 90, 100):
        assert stats.percentile(x, q) == pytest.approx(float(np.percentile(x, q)))
    assert stats.percentile([], 50) is None


def _rec(alg, outcome, t, t_free, clr, force, encs, band="0.3-0.5"):
    return {"scene": f"s{len(encs)}{t}", "algorithm": alg, "outcome": outcome,
            "completion_time_s": t, "free_completion_time_s": t_free,
            "min_clearance_mm": clr, "peak_force_n": force, "speed_band": band,
            "obstacles": encs}


def _enc(material, motion, outcome, lead, by_arm=None):
    return {"material": material, "motion": motion, "outcome": outcome,
            "min_clearance_mm": 0.0 if outcome != "clear" else 50.0,
            "peak_force_n": 0.0 if outcome == "clear" else 100.0, "lead_time_s": lead,
            "closed_by_arm": by_arm}


def test_summary_groups_and_counts():
    recs = [
        _rec("a", "collision", None, 5.0, 0.0, 120.0,
             [_enc("human", "touching", "collision", 0.5, by_arm=True)]),
        _rec("a", "clear", 6.0, 5.0, 80.0, 0.0, [_enc("metal", "static", "clear", None)]),
        _rec("a", "touch", 10.0, 5.0, 0.0, 12.0,
             [_enc("human", "approaching", "touch", 0.1, by_arm=True),
              _enc("metal", "static", "clear", None)], band="0.75-1.0"),
        _rec("b", "clear", 5.5, 5.0, 90.0, 0.0, [_enc("human", "touching", "clear", None)]),
        {**_rec("b", "clear", 7.0, 5.0, 12.0, 0.0, [_enc("metal", "static", "clear", None)]),
         "controlled_stops": 2, "stuck_events": 1, "escapes": 1},
        {**_rec("b", "clear", 7.0, 5.0, 19.9, 0.0, [_enc("metal", "static", "clear", None)]),
         "controlled_stops": 1, "stuck_events": 1, "escapes": 0},
    ]
    s = stats.summarise(recs, ["a", "b"])
    a = s["per_algorithm"]["a"]
    assert a["overall"]["n"] == 3
    assert a["overall"]["collision"]["k"] == 1 and a["overall"]["touch"]["k"] == 1
    assert a["overall"]["completion_ratio"]["median"] == pytest.approx(1.6)  # 1.2, 2.0
    assert a["overall"]["completion_ratio"]["not_completed"] == 1
    assert a["by_material"]["human"]["n"] == 2 and a["by_material"]["metal"]["n"] == 2
    assert a["by_speed_band"]["0.75-1.0"]["touch"]["k"] == 1
    assert a["by_seen"]["seen >= 0.2 s before"]["n"] == 1
    assert a["by_seen"]["seen late"]["n"] == 1
    assert a["contacts"] == 2 and a["contacts_seen_in_time"] == 1
    # both contacts closed by the arm; one of them seen in time: issue 11's invariant
    assert (a["contacts_closed_by_arm"], a["arm_drove_into_seen"]) == (2, 1)
    b = s["per_algorithm"]["b"]["overall"]
    assert b["clear"]["k"] == 3
    # issue 11's measures: clear under 20 mm (12.0 and 19.9, not 90), stops, stuck, escaped
    assert (b["clear_under_20mm"], b["with_controlled_stop"], b["stuck"], b["escaped"]) \
        == (2, 2, 2, 1)
    assert (a["overall"]["clear_under_20mm"], a["overall"]["stuck"]) == (0, 0)
    md = stats.format_markdown(s)
    assert "| `a` | 3 | 33% [6, 79]" in md  # Wilson 1/3: 0.0615, 0.7923


class _Fut:
    def __init__(self, v):
        self.v = v

    def result(self):
        return self.v


class _FakeClient:
    def submit(self, fn, task, pure=True):
        assert pure is False  # every task is a fresh simulation
        return _Fut(fn(task))

    def scheduler_info(self):
        return {"workers": {"a": {"nthreads": 2}, "b": {"nthreads": 1}}}

    def close(self):
        pass


class _Done:
    def __init__(self, fs):
        self.done = set(fs)


def test_dask_pool_submits_and_waits_through_the_client():
    pool = campaign.DaskPool("tcp://127.0.0.1:1", client=_FakeClient(),
                             wait=lambda fs, return_when: _Done(fs[:1]))
    assert pool.workers == 3
    futs = {pool.submit(lambda t: t["x"] * 2, {"x": x}) for x in (1, 2, 3)}
    done = pool.wait_any(futs)
    assert len(done) == 1 and next(iter(done)).result() in (2, 4, 6)


def test_scheduler_without_dask_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    monkeypatch.setitem(sys.modules, "dask", None)
    with pytest.raises(SystemExit, match=r"--scheduler needs dask.distributed"):
        campaign.DaskPool("tcp://127.0.0.1:8786")


class _Serial:
    workers = 1

    def submit(self, fn, task):
        f = Future()
        f.set_result(fn(task))
        return f

    def wait_any(self, futures):
        return set(futures)

    def close(self):
        pass


def test_one_scene_end_to_end(tmp_path):
    c = campaign.Campaign(scenes=1, algorithms=["vac+qp+fuzzy+vlim"], seed=5, out=tmp_path)
    seen = []
    summary = campaign.run_campaign(c, _Serial(), lambda st, k, n: seen.append((st, k, n)))
    assert ("scenes", 1, 1) in seen and ("runs", 2, 2) in seen
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    assert len(lines) == 1
    r = json.loads(lines[0])
    assert r["free_completion_time_s"] is not None and r["free_completion_time_s"] > 0
    # the task as planned: the reference trajectory of this scene, started at once
    assert r["planned_completion_s"] == pytest.approx(r["free_completion_time_s"], abs=1.0)
    assert {o["name"] for o in r["obstacles"]} == \
        {o["name"] for o in json.loads(json.dumps(r))["obstacles"]}
    assert r["outcome"] in stats.OUTCOMES
    assert summary["per_algorithm"]["vac+qp+fuzzy+vlim"]["overall"]["n"] == 1
    assert (tmp_path / "scenes" / "gen-5-0000.yaml").is_file()
    assert (tmp_path / "summary.md").read_text().startswith("1 scenes, 1 runs")
    # started again: the scene and both runs are found, nothing is redone
    calls = []
    again = campaign.run_campaign(c, _Serial(), lambda st, k, n: calls.append((st, k, n)))
    assert again == summary or again["per_algorithm"] == summary["per_algorithm"]
    assert ("runs", 2, 2) in calls and len((tmp_path / "runs.jsonl").read_text()
                                           .splitlines()) == 2


def test_a_scene_that_cannot_be_generated_is_counted_and_the_campaign_goes_on(tmp_path,
                                                                          monkeypatch):
    """The generator gives up on an index (no valid draw in MAX_DRAWS tries; seed 7301
    index 13 does): that scene is left out and named in the summary, the others run."""
    real = campaign.scenegen.generate

    def generate(seed, index, cfg=None):
        if index == 1:
            raise campaign.scenegen.SceneGenerationError(
                f"gen-{seed}-0001: no valid obstacles in 40 draws")
        return real(seed, index, cfg)

    monkeypatch.setattr(campaign.scenegen, "generate", generate)
    c = campaign.Campaign(scenes=2, algorithms=["stop"], seed=5, out=tmp_path,
                          free_runs=False)
    seen = []
    summary = campaign.run_campaign(c, _Serial(), lambda st, k, n: seen.append((st, k, n)))
    assert summary["scenes_not_generated"] == [
        {"index": 1, "error": "gen-5-0001: no valid obstacles in 40 draws"}]
    assert summary["scenes"] == 1 and ("scenes", 2, 2) in seen and ("runs", 1, 1) in seen


def test_eval_cli_names_a_bad_algorithm():
    from proxgate.cli import main

    with pytest.raises(SystemExit, match=r"--algorithms: expected names from .*'neo'.* got "
                       r"\['bogus'\]"):
        main(["eval", "--algorithms", "vac,bogus", "--scenes", "1"])
