"""Why an adapting line fails a claim, in one sentence read from its diagnostics.

Every ART adaptation records the teacher's true target return before and after it, its
KL from the original teacher and the spurious part of its adapted reward (`ART.diagnose`).
These decide which ingredient a failing claim hinges on:

- the teacher ends worse with spurious reward whose CI is above 0: the reward model (M + E
  pays where the true reward is 0, and the teacher's PPO farms it; the larger of M's and
  E's parts is named);
- the teacher ends worse without it: the models miss real rewards (false negatives);
- the teacher does not improve and started at about 0 on the target: the source teacher
  (the student's data hold no target reward for E to learn);
- the teacher does not improve otherwise: the adaptation (it moved, KL given, without gain);
- the teacher improves on average but some seeds' teachers end worse: the reward model on
  those seeds;
- the teacher improves on every seed but the student does not beat the non-adaptive one:
  the schedule (the adapted teacher advises too late or too little to show in the AUC).
"""

from __future__ import annotations

import math

# A true target return below this is "about 0" (every env's returns are >= 0 at their best;
# navigation's and USAR's are in [0, 1.1]).
NEAR_ZERO = 0.02


def _mean(stat) -> float:
    return math.nan if not stat else float(stat.get("mean", math.nan))


def fmt_stat(stat) -> str:
    """A statistic as "mean [lo, hi]" (3 decimals), "n/a" where it is missing or NaN."""
    if not stat or not math.isfinite(stat.get("mean", math.nan)):
        return "n/a"
    return f"{stat['mean']:.3f} [{stat['lo']:.3f}, {stat['hi']:.3f}]"


def _worse_seeds(before, after) -> tuple[int, int]:
    """(seeds whose teacher ends below where it started, seeds) from the per-seed values."""
    b, a = (before or {}).get("per_seed") or [], (after or {}).get("per_seed") or []
    return sum(x < y for x, y in zip(a, b, strict=False)), min(len(a), len(b))


def hinge(label: str, diagnostics: list[dict], teacher_worse: bool,
          student_beats: bool, student=None, non_adaptive=None) -> str | None:
    """The sentence for `label`'s failing claims (None where both hold or nothing ran);
    `student` and `non_adaptive` are the two students' AUC statistics, where known."""
    if not diagnostics or (not teacher_worse and student_beats):
        return None
    first, last = diagnostics[0], diagnostics[-1]
    before, after = first["teacher_target_return_before"], last["teacher_target_return_after"]
    spur = last.get("spurious_reward")
    moves = (f"{label}'s teacher goes {fmt_stat(before)} -> {fmt_stat(after)} on the true "
             "target reward")
    if teacher_worse:
        if spur and spur.get("lo", 0.0) > 0:
            m, e = _mean(last.get("spurious_reward_m")), _mean(last.get("spurious_reward_e"))
            part = "M" if abs(m) >= abs(e) else "E"
            return (f"{moves} while collecting {fmt_stat(spur)} adapted reward an episode where "
                    f"the true reward is 0 (M {m:.3f}, E {e:.3f}): it hinges on the reward "
                    f"model, whose {part} pays off the data and the teacher's PPO farms it.")
        return (f"{moves} without spurious reward ({fmt_stat(spur)} an episode): it hinges on "
                "the reward model missing real rewards (false negatives of M + E).")
    kl = _mean(last.get("teacher_kl_from_start"))
    if _mean(after) <= _mean(before) or not math.isfinite(_mean(after)):
        if _mean(before) < NEAR_ZERO:
            return (f"{moves}: it hinges on the source teacher, which never reaches the "
                    "target reward, so the student's data hold none for E to learn "
                    f"(KL {kl:.3f} from its start).")
        return (f"{moves}: it hinges on the adaptation, which moves the teacher (KL "
                f"{kl:.3f} from its start) without gain on the target.")
    aucs = ""
    if student and non_adaptive:
        ahead = _mean(student) > _mean(non_adaptive)
        aucs = (f" (AUC {fmt_stat(student)} against {fmt_stat(non_adaptive)}: "
                + ("ahead, within the CIs)" if ahead else "not ahead)"))
    worse, n = _worse_seeds(before, after)
    if worse:
        return (f"{moves}, yet its student does not beat the non-adaptive one{aucs}: {worse} "
                f"of {n} seeds' teachers end below where they started, so it hinges on the "
                "reward model on those seeds (the spurious reward they collect: "
                f"{fmt_stat(spur)} an episode over all seeds).")
    return (f"{moves} on every seed, yet its student does not beat the non-adaptive "
            f"one{aucs}: it hinges on the schedule (the adapted teacher advises too late or "
            "too little to show in the AUC).")
