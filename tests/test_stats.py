"""Autonomy statistics (Table 1): hand-worked runs, the paper's numbers reproduced from a synthetic log, errors."""
import numpy as np
import pytest

from findjax import cli
from findjax.analysis import table1 as S


def test_hand_worked_two_workspaces():
    # workspace 0, episodes in order 0..5: interventions after episodes 1 and 4 -> runs [0,1], [2,3,4], [5]
    # workspace 1, episodes 0..3 given out of order, no intervention -> one run of 4 episodes
    ws = [0, 0, 0, 0, 0, 0, 1, 1, 1, 1]
    ep = [0, 1, 2, 3, 4, 5, 3, 1, 0, 2]
    flag = [0, 1, 0, 0, 1, 0, 0, 0, 0, 0]
    cat = [-1, 0, -1, -1, 2, -1, -1, -1, -1, -1]
    steps = [10, 20, 30, 40, 50, 60, 5, 5, 5, 5]
    # timestamps: workspace 0 episodes back to back from t = 0 (10 s per 10 steps); workspace 1 from t = 100
    start0 = np.cumsum([0] + steps[:6])[:6].astype(float)
    end0 = start0 + np.array(steps[:6])
    start1 = 100 + np.array([15.0, 5.0, 0.0, 10.0])  # for episodes 3,1,0,2
    end1 = start1 + 5
    st = S.autonomy_stats(
        flag, cat, workspace=ws, episode_index=ep, steps=steps,
        start_time=np.concatenate([start0, start1]), end_time=np.concatenate([end0, end1]),
    )
    assert st.episodes == 10 and st.episodes_without_intervention == 8 and st.interventions == 2
    assert st.by_category == (1, 0, 1, 0)
    assert st.intervention_ratio == pytest.approx(0.2)
    assert st.longest_run_episodes == 4  # workspace 1
    assert st.longest_run_steps == 120  # workspace 0, episodes 2..4: 30 + 40 + 50
    assert st.longest_run_seconds == pytest.approx(120.0)  # 30 s .. 150 s
    assert st.workspaces == 2 and st.total_steps == 230
    assert st.robot_seconds == pytest.approx(210.0 + 20.0)
    # without timestamps: time from steps x control period
    st2 = S.autonomy_stats(flag, cat, workspace=ws, episode_index=ep, steps=steps, seconds_per_step=0.1)
    assert st2.longest_run_seconds == pytest.approx(12.0) and st2.robot_seconds == pytest.approx(23.0)
    # no steps, no time
    st3 = S.autonomy_stats(flag, cat, workspace=ws, episode_index=ep)
    assert st3.longest_run_steps is None and st3.longest_run_seconds is None and st3.longest_run_episodes == 4


def test_paper_table_from_a_synthetic_log():
    """456 episodes of ~47.4 s in one 6 h run, 30 interventions (21/7/2) placed so the longest stretch is 48 min."""
    n = 456
    dur = 6 * 3600 / n
    flag = np.zeros(n, bool)
    # the longest stretch: episodes 0..60 (61 episodes, 61 x 47.37 s = 48.2 min) ends with the first intervention
    pos = [60] + list(np.linspace(75, 455, 29).astype(int))
    flag[pos] = True
    cat = np.full(n, -1)
    cat[pos] = [0] * 21 + [1] * 7 + [2] * 2
    start = np.arange(n) * dur
    st = S.autonomy_stats(flag, cat, start_time=start, end_time=start + dur)
    assert (st.episodes, st.episodes_without_intervention, st.interventions) == (456, 426, 30)
    assert st.by_category == (21, 7, 2, 0)
    assert st.intervention_ratio == pytest.approx(0.0658, abs=5e-5)
    assert st.longest_run_episodes == 61
    assert st.longest_run_seconds / 60 == pytest.approx(48.16, abs=0.01)
    assert st.robot_seconds == pytest.approx(6 * 3600)
    md = S.format_table(st)
    lines = md.splitlines()
    assert lines[0] == "| | this run | paper (Table 1) |"
    assert "| intervention ratio | 6.58% | 6.58% |" in lines
    assert "| interventions | 30 | 30 |" in lines
    assert "| - object dropped in unfavourable pose | 21 | 21 |" in lines
    assert "| - unstable physics (simulation only) | 0 | - |" in lines
    assert "| longest uninterrupted run | 48.2 min | 48 min |" in lines
    assert "| robot time | 6.00 h | 6 h |" in lines
    assert "paper" not in S.format_table(st, paper=False)


def test_errors_name_the_field():
    with pytest.raises(ValueError, match="category"):
        S.autonomy_stats([0, 1])
    with pytest.raises(ValueError, match="category"):
        S.autonomy_stats([0, 1], [0, 4])
    with pytest.raises(ValueError, match="workspace"):
        S.autonomy_stats([0, 0], workspace=[0, 0, 1])
    with pytest.raises(ValueError, match="start_time"):
        S.autonomy_stats([0, 0], start_time=[0.0, np.nan], end_time=[1.0, 2.0])
    with pytest.raises(ValueError, match="end_time"):
        S.autonomy_stats([0, 0], start_time=[0.0, 5.0], end_time=[1.0, 2.0])
    with pytest.raises(ValueError, match="intervention"):
        S.autonomy_stats([0, 2])


def test_command_on_npz(tmp_path, capsys):
    p = tmp_path / "run.npz"
    np.savez(p, intervention=np.array([0, 1, 0, 0]), category=np.array([-1, 3, -1, -1]),
             steps=np.array([100, 100, 100, 100]))
    assert cli.main(["stats", str(p), "--seconds-per-step", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "| interventions | 1 | 30 |" in out
    assert "| intervention ratio | 25.00% | 6.58% |" in out
    assert "| longest run (episodes) | 2 | - |" in out
    assert "| longest uninterrupted run | 20.0 s | 48 min |" in out
    bad = tmp_path / "bad.npz"
    np.savez(bad, steps=np.array([1]))
    with pytest.raises(ValueError, match="intervention"):
        cli.main(["stats", str(bad)])
