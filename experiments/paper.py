"""The paper's experiments (FFAN paper, section IV), as run by `ffan paper NAME` / `make paper`.

Each entry names the closed-loop evaluations it needs: (goal set, method, K), with K None for
the checkpoint's own setting (checkpoints/ffan/policy.json). Evaluations shared by several
experiments run once and are cached under results/paper/runs/.
"""

SINGLE_STEP = ("aligned", "easy", "medium", "hard")


def get_config() -> dict:
    return {
        "ckpt": "checkpoints/ffan",
        "ffn_ckpt": "checkpoints/ffn",
        # FFN trained on FFAN's procedural folds too (experiments/ffn_procedural.py): the fair
        # comparison's second FFN variant, "ffn-procedural".
        "ffn_procedural_ckpt": "checkpoints/ffn_procedural",
        "goals_dir": "datasets/goals",
        "experiments": {
            # Table I: aligned goals, FFN against FFAN without alignment, particle distance.
            "table1": {
                "runs": [
                    ("aligned", "ffn", None),
                    ("aligned", "ffn-procedural", None),
                    ("aligned", "ffan-noalign", None),
                ]
            },
            # Fig. 5: FFN (both variants), FFAN and FFAN-GT on the single-step sets, both metrics.
            "fig5": {
                "runs": [
                    (s, m, None)
                    for s in SINGLE_STEP
                    for m in ("ffn", "ffn-procedural", "ffan", "ffan-gt")
                ]
            },
            # Table II: FFAN with one FlowNet pass (K=1) against Alg. 1's K=3.
            "table2": {"runs": [(s, "ffan", k) for s in SINGLE_STEP for k in (1, 3)]},
            # Fig. 6: validation flow error against K (no simulator; needs the val split).
            "fig6": {"iterations": [1, 2, 3, 4]},
            # Multi-step goals, one action per sub-goal.
            "multistep": {
                "runs": [
                    ("multistep", m, None) for m in ("ffn", "ffn-procedural", "ffan", "ffan-gt")
                ]
            },
            # Fig. 1-style pictures: start, goal, FFN's and FFAN's results on medium goals.
            "qualitative": {
                "runs": [("medium", "ffn", None), ("medium", "ffan", None)],
                "goals": 4,
            },
        },
        # The paper's numbers (mm), for the README's comparison.
        "paper": {
            "ffn_aligned_mm": 4.26,
            "ffan_aligned_mm": 5.54,
            "ffan_no_iteration_mm": 10.59,
        },
    }
