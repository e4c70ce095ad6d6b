"""Counterbalancing and stored randomization."""
from __future__ import annotations

import itertools
import sqlite3
from collections import Counter

import pytest

from study_app import load_study, plan_participant, williams_square
from study_app.constants import LIKERT, METHODS, RANKING, REFERENCE, REPEAT

from .helpers import Participant


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_williams_square_is_balanced(n):
    rows = williams_square(n)
    assert len(rows) == (n if n % 2 == 0 else 2 * n)
    for row in rows:
        assert sorted(row) == list(range(n))
    for col in range(n):
        counts = Counter(row[col] for row in rows)
        assert len(set(counts.values())) == 1 and len(counts) == n
    pairs = Counter((row[i], row[i + 1]) for row in rows for i in range(n - 1))
    assert set(pairs) == {(a, b) for a, b in itertools.permutations(range(n), 2)}
    assert len(set(pairs.values())) == 1


def test_positions_are_counterbalanced_within_each_participant(study_file):
    study = load_study(study_file)
    for seq in range(4):
        plan = plan_participant(study, seq)
        ranking = [t for t in plan.trials if t.kind == RANKING]
        assert len(ranking) == 12
        assert sorted(t.identity for t in ranking) == sorted(study.identities)
        # over the first 10 trials (one full square), each method sits twice at each position
        counts = Counter((pos, img.method) for t in ranking[:10] for pos, img in t.items if pos)
        assert set(counts.values()) == {2} and len(counts) == 25
        for t in plan.trials:
            if t.kind in (RANKING, REPEAT):
                assert t.items[0][1].method == REFERENCE
                assert sorted(img.method for pos, img in t.items[1:]) == sorted(METHODS)
                assert {img.identity for _, img in t.items} == {t.identity}


def test_part2_orders_are_balanced_across_participants(study_file):
    study = load_study(study_file)
    first = Counter()
    orders = set()
    for seq in range(10):
        plan = plan_participant(study, seq)
        order = tuple(t.method for t in plan.trials if t.kind == LIKERT)
        assert sorted(order) == sorted(METHODS)
        orders.add(order)
        first[order[0]] += 1
    assert len(orders) == 10 and set(first.values()) == {2}


def test_randomization_is_seeded_and_differs_between_participants(study_file):
    study = load_study(study_file)
    a, b = plan_participant(study, 0), plan_participant(study, 0)
    assert [(t.kind, t.identity, [i.image_id for _, i in t.items]) for t in a.trials] == \
           [(t.kind, t.identity, [i.image_id for _, i in t.items]) for t in b.trials]
    c = plan_participant(study, 1)
    assert [t.identity for t in a.trials] != [t.identity for t in c.trials]


def test_repeat_trial_repeats_an_earlier_identity_later(study_file):
    study = load_study(study_file)
    for seq in range(20):
        plan = plan_participant(study, seq)
        kinds = [t.kind for t in plan.trials]
        r = kinds.index(REPEAT)
        rep = plan.trials[r]
        src = plan.trials[rep.repeat_of]
        assert src.kind == RANKING and src.identity == rep.identity
        assert r - rep.repeat_of >= 3  # at least two trials in between
        assert max(i for i, k in enumerate(kinds) if k in (RANKING, REPEAT)) < kinds.index(LIKERT)
        assert sum(t.attention for t in plan.trials) == 1


def test_stored_layout_is_the_plan(client, db_path, study_file):
    """The experimenter reproduces every stored plan from the database (the
    participant's seq) and the blinding key of the instance folder (#30); the
    study file alone does not give it."""
    study = load_study(study_file)
    key = client.application.extensions["caristudy"].blinding_key
    people = [Participant(client) for _ in range(3)]
    con = sqlite3.connect(db_path)
    for p in people:
        seq, = con.execute("select seq from participants where public_id = ?",
                           (p.public_id,)).fetchone()
        plan = plan_participant(study, seq, key)
        unkeyed = plan_participant(study, seq)
        assert [img.image_id for t in unkeyed.trials for _, img in t.items] != \
            [img.image_id for t in plan.trials for _, img in t.items]
        rows = con.execute(
            "select t.idx, t.kind, i.position, i.image_id from trials t join trial_items i "
            "on i.trial_id = t.id join participants p on p.id = t.participant_id "
            "where p.public_id = ? order by t.idx, i.position", (p.public_id,)).fetchall()
        want = [(idx, t.kind, pos, img.image_id) for idx, t in enumerate(plan.trials)
                for pos, img in t.items]
        assert rows == want
        seed, = con.execute("select seed from participants where public_id = ?",
                            (p.public_id,)).fetchone()
        assert seed == plan.seed
    con.close()


def test_retest_tau_matches_scipy():
    import numpy as np
    from scipy.stats import kendalltau

    from study_app.quality import retest_tau

    rng = np.random.default_rng(0)
    for _ in range(50):
        a, b = rng.permutation(5) + 1, rng.permutation(5) + 1
        first = dict(zip("abcde", a.tolist()))
        second = dict(zip("abcde", b.tolist()))
        assert retest_tau(first, second) == pytest.approx(kendalltau(a, b).statistic)


def _layout(plan):
    return [(t.kind, t.identity, t.method, [(pos, i.image_id) for pos, i in t.items])
            for t in plan.trials]


def test_random_positions_are_seeded_differ_between_participants_and_use_every_position(
        tmp_path, stimulus_dir):
    from .conftest import write_study
    study = load_study(write_study(tmp_path, stimulus_dir, extra='positions = "random"'))
    assert study.positions == "random"
    assert _layout(plan_participant(study, 3)) == _layout(plan_participant(study, 3))
    orders, counts = set(), Counter()
    for seq in range(10):
        plan = plan_participant(study, seq)
        ranking = [t for t in plan.trials if t.kind in (RANKING, REPEAT)]
        for t in ranking:
            assert sorted(img.method for _, img in t.items[1:]) == sorted(METHODS)
            assert [pos for pos, _ in t.items] == list(range(6))
        per_trial = [tuple(img.method for _, img in t.items[1:]) for t in ranking]
        orders.add(tuple(per_trial))
        counts.update((pos, img.method) for t in ranking for pos, img in t.items if pos)
    assert len(orders) == 10                          # every participant's positions differ
    assert len(counts) == 25                          # every method at every position
    # the square's balance is gone: not every cell is hit equally often over 130 trials
    assert len(set(counts.values())) > 1
    # only the positions change: the identity order and the Likert pages stay
    (tmp_path / "base").mkdir()
    base = load_study(write_study(tmp_path / "base", stimulus_dir))
    assert base.positions == "counterbalanced"
    a, b = plan_participant(study, 0), plan_participant(base, 0)
    assert [t.identity for t in a.trials] == [t.identity for t in b.trials]
    assert [_layout_likert(t) for t in a.trials if t.kind == LIKERT] == \
           [_layout_likert(t) for t in b.trials if t.kind == LIKERT]


def _layout_likert(t):
    return t.method, [i.image_id for _, i in t.items], t.attention


def test_random_likert_order_is_seeded_and_differs_between_participants(tmp_path, stimulus_dir):
    from .conftest import write_study
    study = load_study(write_study(tmp_path, stimulus_dir, extra='likert_order = "random"'))
    orders, first = [], Counter()
    for seq in range(40):
        plan = plan_participant(study, seq)
        order = tuple(t.method for t in plan.trials if t.kind == LIKERT)
        assert sorted(order) == sorted(METHODS)
        assert order == tuple(t.method for t in plan_participant(study, seq).trials
                              if t.kind == LIKERT)
        orders.append(order)
        first[order[0]] += 1
    assert len(set(orders)) > 30 and len(first) == 5   # 120 orders; every method first sometimes
    # not the Williams rows: with 40 participants those repeat every 10
    assert orders[:10] != orders[10:20]


def test_counterbalanced_is_the_default_and_unchanged(tmp_path, stimulus_dir):
    from .conftest import write_study
    default = load_study(write_study(tmp_path, stimulus_dir))
    (tmp_path / "explicit").mkdir()
    explicit = load_study(write_study(
        tmp_path / "explicit", stimulus_dir,
        extra='positions = "counterbalanced"\nlikert_order = "counterbalanced"'))
    for seq in range(12):
        assert _layout(plan_participant(default, seq)) == _layout(plan_participant(explicit, seq))


@pytest.mark.parametrize("key", ["positions", "likert_order"])
def test_bad_ordering_is_refused(tmp_path, stimulus_dir, key):
    from caristudy_common.errors import BadInput

    from .conftest import write_study
    with pytest.raises(BadInput, match=f"{key} must be one of 'counterbalanced', 'random', "
                                       "got 'shuffled'"):
        load_study(write_study(tmp_path, stimulus_dir, extra=f'{key} = "shuffled"'))
