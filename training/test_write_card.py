"""Hand examples for write_card.py's bench parsing, acceptance items and --rebench.
Run: python3 training/test_write_card.py (standard library only; either interpreter)."""

import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import write_card as W  # noqa: E402

HEADER = "| row | images | abs_rel | sq_rel | rmse | rmse_log | a1 | abs_rel (med.) | rmse (med.) | a1 (med.) | dense |"


def row(label, metric, med):
    return f"| {label} | 25 | {metric} | 0 | 0 | 0 | 0 | {med} | 0 | 0 | yes |"


BENCH_FUSION = "\n".join([
    "$ flowdepth --threads 2 bench fusion --step 4",
    "## 7-Scenes redkitchen 200-299 (every 4th frame a target)",
    HEADER,
    "|---|---|---|---|---|---|---|---|---|---|---|",
    "| best single proposal (conf >= 0.5 px only), coverage 99.9% | 25 | 0.4 | 0 | 0 | 0 | 0 | 0.12 | 0 | 0 | no |",
    row("classical fusion", 0.30, 0.11),
    row("network, no pose refinement", 0.20, 0.18),
    row("network + refinement", 0.09, 0.075),
    row("network + refinement + external (simulated)", 0.088, 0.077),
    "| decile | 1 | 2 | 3 | 4 | 5 | 6 | 7 | 8 | 9 | 10 |",
    "|---|---|---|---|---|---|---|---|---|---|---|",
    "| abs_rel | 0.2 | 0.1 | 0.11 | 0.09 | 0.08 | 0.07 | 0.06 | 0.05 | 0.04 | 0.03 |",
    "| abs_rel (med.) | 0.3 | 0.2 | 0.1 | 0.2 | 0.1 | 0.2 | 0.1 | 0.2 | 0.1 | 0.2 |",
])
BENCH_PIPELINE = "\n".join([
    "$ flowdepth --threads 2 bench pipeline",
    "| size | flow ms | refine ms | proposal ms | fusion ms | total ms |",
    "|---|---|---|---|---|---|",
    "| 376x1241 | 50 | 20 | 3 | 100 | 260.5 |",
    "| 480x640 | 40 | 10 | 2 | 60 | 112.0 |",
])


def test_parse_and_acceptance():
    bench = W.parse_bench_fusion(BENCH_FUSION)
    seven = bench["7-Scenes redkitchen 200-299"]
    assert seven["rows"]["best single proposal (conf >= 0.5 px only)"]["dense"] == "no"
    # The metric deciles count; the median-scaled row is neither they nor an ablation row.
    assert seven["deciles"] == [0.2, 0.1, 0.11, 0.09, 0.08, 0.07, 0.06, 0.05, 0.04, 0.03]
    assert sorted(seven["rows"]) == sorted(["best single proposal (conf >= 0.5 px only)", "classical fusion", "network, no pose refinement",
                                            "network + refinement", "network + refinement + external (simulated)"])
    rows = {item: result for _, item, _, result in W.acceptance(bench, BENCH_PIPELINE)}
    assert rows["network + refinement abs_rel, median-scaled <= 0.076"] == "pass"
    assert rows["external proposal lowers abs_rel (median-scaled)"] == "FAIL"
    assert rows["external proposal lowers abs_rel (metric)"] == "pass"
    assert rows["abs_rel falls over confidence deciles, <= 1 inversion"] == "pass"
    assert seven["deciles_med"] == [0.3, 0.2, 0.1, 0.2, 0.1, 0.2, 0.1, 0.2, 0.1, 0.2]
    assert rows["median-scaled abs_rel falls over confidence deciles, <= 1 inversion (reported)"] == "FAIL"
    assert rows["end-to-end median at 376x1241 <= 250 ms (2 threads)"] == "FAIL"
    assert rows["end-to-end median at 480x640 <= 150 ms (2 threads)"] == "pass"


def test_rebench_rewrites_only_the_bench_sections():
    with tempfile.TemporaryDirectory() as tmp:
        paths = {name: os.path.join(tmp, name) for name in ("card.md", "fusion.txt", "pipeline.txt")}
        head, tail = "# card\n\n## Results of this run\n\nkept\n\n", W.BENCH_END + "\n\n- kept too\n"
        with open(paths["card.md"], "w") as f:
            f.write(head + W.BENCH_START + "\n\nold numbers\n\n" + tail)
        for name, text in (("fusion.txt", BENCH_FUSION), ("pipeline.txt", BENCH_PIPELINE)):
            with open(paths[name], "w") as f:
                f.write(text + "\n")
        W.rebench(paths["card.md"], paths["fusion.txt"], paths["pipeline.txt"])
        card = open(paths["card.md"]).read()
    assert card.startswith(head + W.BENCH_START) and card.endswith(tail)
    assert "old numbers" not in card
    assert "### 7-Scenes redkitchen 200-299" in card and "| 480x640 | 40 | 10 | 2 | 60 | 112.0 |" in card
    assert "```sh\nflowdepth --threads 2 bench pipeline\n```" in card
    assert "| 7-Scenes redkitchen 200-299 | network + refinement abs_rel, metric <= 0.10 | 0.0900 | pass |" in card


if __name__ == "__main__":
    tests = [(k, v) for k, v in sorted(globals().items()) if k.startswith("test_")]
    for name, fn in tests:
        fn()
        print("ok", name)
    print(f"{len(tests)} write_card tests passed")
