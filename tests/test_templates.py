"""Templates: a correct, analysed assembly registered as its procedure's standard execution, and what is refused."""

from __future__ import annotations

import shutil
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
from conftest import ANY_HAND_SHARE, needs_hand_model, write_actions

from analysis.hands.keypoints3d import read_keypoints3d
from analysis.verdict.templates import add_template, load_template
from recorder.config import load_procedure
from recorder.errors import AsmcheckError


@needs_hand_model
@pytest.mark.slow
def test_a_correct_assembly_becomes_the_template(analysed_session, tmp_path: Path) -> None:
    session = tmp_path / "s"
    shutil.copytree(analysed_session.path, session)
    proc = load_procedure(overrides=[f'templates.dir="{tmp_path / "templates"}"', ANY_HAND_SHARE])
    X = read_keypoints3d(session / "analysis" / "keypoints3d.parquet")["X"]
    T = len(X)
    actions_json = session.resolve() / "analysis" / "actions.json"
    write_actions(session, [0, 20, 40])
    with pytest.raises(AsmcheckError) as info:
        add_template([session], proc)
    assert str(info.value) == f"{actions_json}: not a correct assembly, cannot be a template (actions [1, 2], expected [1, 2, 3, 4, 5])"
    cuts = [0, 20, 40, 60, 80, T - 1]
    write_actions(session, cuts, flags=("action 2 repeated",))
    with pytest.raises(AsmcheckError, match=r"not a correct assembly, cannot be a template \(action 2 repeated\)$"):
        add_template([session], proc)
    acts = write_actions(session, cuts)
    assert load_template(proc) is None
    template = add_template([session], proc)
    assert template.session == session.resolve() and template.actions.keys() == {1, 2, 3, 4, 5}
    for a in acts:
        np.testing.assert_array_equal(template.joints[a["action"]], X[a["start_set"] : a["end_set"] + 1])
    again = load_template(proc)
    assert again.actions == template.actions and all(np.array_equal(again.joints[k], template.joints[k], equal_nan=True) for k in template.joints)
    with pytest.raises(AsmcheckError, match="a template for this procedure exists; pass --force to replace it"):
        add_template([session], proc)
    assert add_template([session], proc, force=True).actions == template.actions
    # three repetitions: every one checked before anything is written, each one's hand kept
    others = [tmp_path / "s2", tmp_path / "s3"]
    for o in others:
        shutil.copytree(session, o)
    write_actions(others[1], [0, 20, 40])
    with pytest.raises(AsmcheckError, match="not a correct assembly"):
        add_template([session, *others], proc, force=True)
    assert len(load_template(proc).repetitions) == 1
    write_actions(others[1], [0, 20, 46, 60, 80, T - 1])
    with pytest.raises(AsmcheckError, match="given twice"):
        add_template([session, session, others[0]], proc, force=True)
    three = add_template([session, *others], proc, force=True)
    assert [r.session for r in three.repetitions] == [session.resolve(), *(o.resolve() for o in others)] and three.session == session.resolve()
    assert [len(j) for j in three.action_joints(2)] == [21, 21, 27] and three.thresholds is None
    np.testing.assert_array_equal(load_template(proc).action_joints(2)[2], X[20:47])


@needs_hand_model
@pytest.mark.slow
def test_an_action_with_too_little_hand_is_refused(analysed_session, tmp_path: Path) -> None:
    session = tmp_path / "s"
    shutil.copytree(analysed_session.path, session)
    X = read_keypoints3d(session / "analysis" / "keypoints3d.parquet")["X"]
    cuts = [0, 20, 40, 60, 80, len(X) - 1]
    whole = np.all(np.isfinite(X), axis=(1, 2))  # frame sets with the whole hand fused
    shares = [float(whole[s : e + 1].mean()) for s, e in pairwise(cuts)]
    need = round(min(shares) + 0.05, 2)  # refuses the least-seen action, or one before it
    assert need <= 1.0, shares
    first = next(k for k, share in enumerate(shares) if share < need)
    proc = load_procedure(overrides=[f'templates.dir="{tmp_path / "templates"}"', f"settings.score.min_hand_share={need}"])
    write_actions(session, cuts)
    with pytest.raises(AsmcheckError) as info:
        add_template([session], proc)
    problem = f"action {first + 1} (action {first + 1}): the hand was fused in {shares[first]:.0%} of its frame sets (a template needs {need:.0%})"
    assert str(info.value) == f"{session.resolve() / 'analysis' / 'keypoints3d.parquet'}: {problem}; choose another session"
    assert load_template(proc) is None
