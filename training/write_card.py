"""Writes the model card models/fusion.md from what a training run recorded: the sidecar's
provenance (models/fusion.json), the ONNX checks and latency (RUN/check.json), the Rust
comparison (RUN/probe.json), the held-out pre-check (RUN/heldout.json) and the log.
Numbers only from those files; the ablation, confidence-decile and latency sections are
the verbatim output of `flowdepth bench fusion` / `flowdepth bench pipeline` when given
(--bench-fusion, --bench-pipeline: files holding that output, with the command that made
it on the first line after `$ `), else marked placeholders.

    /usr/bin/python3 training/write_card.py --model models/fusion.onnx --run RUN --out models/fusion.md \
        [--bench-fusion FILE] [--bench-pipeline FILE]
    # a pipeline change around the same model: rewrite only the card's bench sections
    /usr/bin/python3 training/write_card.py --rebench models/fusion.md --bench-fusion FILE --bench-pipeline FILE
"""

import argparse
import hashlib
import json
import os


def load(path):
    return json.load(open(path)) if os.path.exists(path) else None


def fmt(x, digits=4):
    return "n/a" if x is None else f"{x:.{digits}f}"


# The decile rows of `bench fusion`: metric (the acceptance item) and median-scaled per image.
DECILE_ROWS = {"| abs_rel |": "deciles", "| abs_rel (med.) |": "deciles_med"}


def parse_bench_fusion(text):
    """{dataset: {"rows": {label: {"abs_rel", "abs_rel_med", "dense"}}, "deciles": [...],
    "deciles_med": [...] or None}} from the markdown `flowdepth bench fusion` prints."""
    out, current = {}, None
    for line in text.splitlines():
        if line.startswith("## "):
            current = out.setdefault(line[3:].split(" (")[0], {"rows": {}, "deciles": None, "deciles_med": None})
        elif current is not None and line.startswith(tuple(DECILE_ROWS)):
            key = next(k for prefix, k in DECILE_ROWS.items() if line.startswith(prefix))
            current[key] = [float(x) for x in line.strip("| \n").split("|")[1:]]
        elif current is not None and line.startswith("| ") and not line.startswith(("| row", "| decile", *DECILE_ROWS)):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if len(cells) == 11:
                label = cells[0].split(", coverage")[0]
                current["rows"][label] = {"abs_rel": float(cells[2]), "abs_rel_med": float(cells[7]), "dense": cells[10]}
    return out


def inversions(values):
    return sum(1 for a, b in zip(values, values[1:]) if b > a)


def acceptance(bench, pipeline_text):
    """The acceptance items of issue 4 that the benches measure, computed from their output."""
    rows = []
    ok = lambda c: "pass" if c else "FAIL"  # noqa: E731
    for name, d in bench.items():
        r = d["rows"]
        net, cls = r.get("network + refinement"), r.get("classical fusion")
        nor, ext = r.get("network, no pose refinement"), r.get("network + refinement + external (simulated)")
        if not (net and cls and nor and ext):
            continue
        seven = name.startswith("7-Scenes")
        tag = "" if seven else " (reported)"
        if seven:
            rows.append((name, "network + refinement abs_rel, median-scaled <= 0.076", f"{net['abs_rel_med']:.4f}", ok(net["abs_rel_med"] <= 0.076)))
            rows.append((name, "network + refinement abs_rel, metric <= 0.10", f"{net['abs_rel']:.4f}", ok(net["abs_rel"] <= 0.10)))
        for key, label in (("abs_rel", "metric"), ("abs_rel_med", "median-scaled")):
            gain = 1 - net[key] / cls[key]
            rows.append((name, f">= 10% lower abs_rel than classical ({label}){tag}", f"{net[key]:.4f} vs {cls[key]:.4f}: {100 * gain:.1f}% lower", ok(gain >= 0.10)))
        for key, label in (("abs_rel", "metric"), ("abs_rel_med", "median-scaled")):
            rows.append((name, f"refinement lowers abs_rel ({label}){tag}", f"{nor[key]:.4f} -> {net[key]:.4f}", ok(net[key] < nor[key])))
            rows.append((name, f"external proposal lowers abs_rel ({label}){tag}", f"{net[key]:.4f} -> {ext[key]:.4f}", ok(ext[key] < net[key])))
        dense = all(v["dense"] == "yes" for k, v in r.items() if not k.startswith("best single"))
        rows.append((name, f"every fused output dense{tag}", "yes" if dense else "no", ok(dense)))
        # The metric deciles are the item; the median-scaled ones are reported beside it.
        for key, label, suffix in (("deciles", "abs_rel", tag), ("deciles_med", "median-scaled abs_rel", " (reported)")):
            if d[key]:
                n = inversions(d[key])
                rows.append((name, f"{label} falls over confidence deciles, <= 1 inversion{suffix}", f"{n} inversion(s)", ok(n <= 1)))
    for line in (pipeline_text or "").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 6 and cells[0] in ("376x1241", "480x640"):
            limit = 250 if cells[0] == "376x1241" else 150
            rows.append(("bench pipeline", f"end-to-end median at {cells[0]} <= {limit} ms (2 threads)", f"{cells[5]} ms", ok(float(cells[5]) <= limit)))
    return rows


BENCH_START = "## Ablation and confidence deciles (`flowdepth bench fusion`)"
BENCH_END = "## Limitations"


def read_bench(path):
    """A bench output file: (its whole text, the lines to quote: the command of a first line
    `$ CMD` as a sh block, then the output)."""
    text = open(path).read()
    lines = text.strip("\n").splitlines()
    quoted = []
    if lines and lines[0].startswith("$ "):
        quoted, lines = [f"```sh\n{lines[0][2:]}\n```\n"], lines[1:]
    return text, quoted + ["\n".join(lines)]


def bench_sections(bench_fusion, bench_pipeline):
    """The card's sections from the benches' output files (None: a placeholder), from BENCH_START
    up to BENCH_END."""
    fusion = read_bench(bench_fusion) if bench_fusion else None
    pipeline = read_bench(bench_pipeline) if bench_pipeline else None
    L = []
    w = L.append
    w(BENCH_START + "\n")
    if fusion:
        w("Held-out 7-Scenes redkitchen 200-299 and ICL-NUIM 150-210 (never trained on), built-in flow, source poses perturbed "
          "by exactly 1 deg / 5 cm (seeded), indoor cap 10 m; metric and median-scaled. The verbatim output of:\n")
        *command, body = fusion[1]
        L.extend(command)
        w(body.replace("## ", "### ") + "\n")
    else:
        w("**To be filled by `flowdepth bench fusion`** (held-out 7-Scenes redkitchen 200-299 and ICL-NUIM 150-210; best single "
          "proposal, classical fusion, network without/with refinement, network + external, RGB only; metric and median-scaled; "
          "mean abs_rel by decile of fused confidence). Pass its output to `write_card.py --bench-fusion`.\n")
    w("## End-to-end latency (`flowdepth bench pipeline`)\n")
    if pipeline:
        *command, body = pipeline[1]
        L.extend(command)
        w(body + "\n")
    else:
        w("**To be filled by `flowdepth bench pipeline`** (pass its output to `write_card.py --bench-pipeline`).\n")

    if fusion:
        rows = acceptance(parse_bench_fusion(fusion[0]), pipeline[0] if pipeline else None)
        w("## Acceptance items of issue 4 (computed by `write_card.py` from the bench output above)\n")
        w("| data | item | measured | result |\n|---|---|---|---|")
        for r in rows:
            w("| " + " | ".join(r) + " |")
        w("")
    return L


def rebench(card, bench_fusion, bench_pipeline):
    """Rewrites only the bench sections of an existing card: after a change to the pipeline
    around an unchanged model (the benches' numbers move, the training record does not)."""
    text = open(card).read()
    start, end = text.index(BENCH_START), text.index(BENCH_END)
    with open(card, "w") as f:
        f.write(text[:start] + "\n".join(bench_sections(bench_fusion, bench_pipeline)) + "\n" + text[end:])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--model")
    p.add_argument("--run")
    p.add_argument("--out")
    p.add_argument("--bench-fusion", help="output of `flowdepth bench fusion` with this model")
    p.add_argument("--bench-pipeline", help="output of `flowdepth bench pipeline` with this model")
    p.add_argument("--rebench", metavar="CARD", help="only rewrite CARD's bench sections (needs --bench-fusion and --bench-pipeline)")
    args = p.parse_args()
    if args.rebench:
        if not (args.bench_fusion and args.bench_pipeline):
            p.error("--rebench needs --bench-fusion and --bench-pipeline")
        rebench(args.rebench, args.bench_fusion, args.bench_pipeline)
        return
    if not (args.model and args.run and args.out):
        p.error("--model, --run and --out are required (or --rebench CARD)")
    config = json.load(open(os.path.splitext(args.model)[0] + ".json"))
    prov = config["provenance"]
    check = load(os.path.join(args.run, "check.json")) or {}
    probe_text = open(os.path.join(args.run, "probe.json")).read() if os.path.exists(os.path.join(args.run, "probe.json")) else "[]"
    probe = json.loads(probe_text.strip().splitlines()[-1]) if probe_text.strip() else []
    held = load(os.path.join(args.run, "heldout.json"))
    sha = hashlib.sha256(open(args.model, "rb").read()).hexdigest()
    data = prov["data"]
    exp = data.get("export_provenance") or {}
    samples = data["samples"]
    t = prov["time_s"]
    val = prov.get("final_validation") or {}
    tr = prov["final_train_losses"]
    commit = exp.get("built_from_commit") or exp.get("git_commit")
    L = []
    w = L.append
    w("# Fusion network: model card\n")
    w("The depth fusion network of flowdepth (Xie et al., \"Video Depth Estimation by Fusing Flow-to-Depth "
      "Proposals\", IROS 2020, sec. III-C): it takes the RGB target and up to 4 proposal slots (flow-to-depth "
      "proposals, external depth maps) with their confidences and returns one dense depth map with a confidence. "
      "flowdepth runs it with `--fusion onnx` (default model path `models/fusion.onnx`, sidecar `models/fusion.json`; "
      "contract in `src/fusion/onnx.rs`).\n")
    w("| file | what |\n|---|---|")
    w(f"| `fusion.onnx` | the network, {check.get('bytes', os.path.getsize(args.model))} bytes, sha256 `{sha}`, opset {check.get('opset', 17)}, dynamic H and W |")
    w("| `fusion.json` | the sidecar (`FusionModelConfig`): slots 4, downsample 2, pad_multiple 16, confidence_tau 0.1, tensor names, provenance |")
    w("| `fusion_loss.png` | training and validation loss curves of this run |")
    w("| `fusion.md` | this card (written by `training/write_card.py` from the run's records) |\n")

    w("## How it was made (the exact command)\n")
    w("```sh")
    w("scripts/setup --training      # .venv with onnxruntime (PyPI) + Debian python3-torch / matplotlib / pil")
    w(prov.get("train_sh_command") or f"SEED={prov['seed']} STEPS={prov['steps']} FLOWDEPTH_REV={commit or 'HEAD'} training/train.sh")
    w("```\n")
    w("`training/train.sh` builds flowdepth from a commit (`git archive`, release build) or takes `FLOWDEPTH_BIN`, exports the "
      "training and held-out data with `flowdepth export-fusion-data` (`training/export_data.sh`; with `REUSE_DATA=1` an "
      "existing export is kept: its own record, below, names the binary and commit that made it), trains "
      "(`training/train_fusion.py`, 2 CPU threads), checks the ONNX file in ONNX Runtime and against the Rust "
      "code (with the `FLOWDEPTH_BIN` / built binary), runs the held-out pre-check and writes this card. The training step itself was:\n")
    w(f"```\n{prov['command']}\n```\n")
    w(f"- Seed {prov['seed']} (Python `random`, numpy, torch; also the export seed). Steps {prov['steps']} x batch {prov['batch']}. "
      f"{prov['optimizer']}.")
    w(f"- Time: {t['train'] / 60:.1f} min wall-clock for training (+ {t['load']:.0f} s loading), process CPU time "
      f"{t['process_cpu'] / 60:.1f} min ({prov['hardware']['threads']} threads; the 2-core machine was shared with other work, "
      f"so CPU time / 2 = {t['process_cpu'] / 120:.1f} min is the time on 2 dedicated cores). "
      f"Hardware: {prov['hardware']['cpu']}, torch {prov['hardware']['torch']} (Debian python3-torch, CPU).")
    if exp:
        w(f"- Data made by flowdepth built from commit `{commit}` "
          + ("(clean `git archive` of it)" if exp.get("built_from_commit") else f"(working tree, dirty: {exp.get('git_dirty')})")
          + f", binary sha256 `{exp.get('binary_sha256', 'n/a')}`, exported {exp.get('exported', 'n/a')}.")
    git = prov.get("flowdepth_git") or {}
    modified = git.get("modified") or []
    w(f"- Training-script state: flowdepth repository at `{git.get('commit')}`, "
      + (f"with these files differing from it when the run was recorded: {', '.join(f'`{m}`' for m in modified)}"
         + (" (the run's own output)" if all(m.split()[-1].startswith("models/") for m in modified) else "") + "."
         if git.get("dirty") else "clean."))
    w("- Reproducibility: the same command on the same machine type and thread count reproduces the weights "
      "(fixed seeds, deterministic CPU kernels, a fixed step count); other CPUs or torch builds may differ in float rounding. "
      "If the flow code changes, the exported data and so the model change: rerun the command.\n")

    w("## Data\n")
    w("| source | frames used | training samples | validation samples | licence |\n|---|---|---|---|---|")
    lic = {"seven_scenes": ("Microsoft 7-Scenes, redkitchen: frames 0-199, every frame a target, once per draw of the pose noise (sources among 0-199 only)", "Microsoft Research 7-Scenes terms: **non-commercial research use only**"),
           "icl_nuim": ("Augmented ICL-NUIM livingroom1 (clean): frames 0-149, every frame a target, once per draw of the pose noise (sources among 0-149 only); poses are Open3D's estimate", "ICL-NUIM CC BY 3.0 (Handa et al., ICRA 2014; Choi et al., CVPR 2015)"),
           "synthetic": ("flowdepth's procedural generator (`src/eval/fusion_data.rs`, `src/synthetic.rs`): textured streets (416x128) and rooms (320x240), 5-frame camera paths, image noise", "generated by this project")}
    for key in ("seven_scenes", "icl_nuim", "synthetic"):
        if key in samples:
            w(f"| {key} | {lic[key][0]} | {samples[key]['train']} | {samples[key]['validation']} | {lic[key][1]} |")
    w("")
    per_side = exp.get("sources_per_side", 1)
    w("Every sample is made by flowdepth itself (`flowdepth export-fusion-data`): built-in flow (medium preset), "
      + ("sources chosen with `sources_per_side` 2 (per side the nearest frame beyond T and the nearest past it beyond 2 T: "
         "up to 4 flow slots), " if per_side == 2 else "")
      + (f"source poses perturbed by 1 deg / 5 cm: for a share {exp['pose_noise_at_max']:g} of the targets (drawn) every source by exactly that "
         "(the benches' protocol), for the others by magnitudes uniform up to it (seeded; " if exp.get("pose_noise_at_max") else
         "source poses perturbed by up to 1 deg / 5 cm (uniform, seeded; ")
      + "each real target exported "
      f"{exp.get('draws', 1)} time(s), each with its own draw), pose refinement with a 1 deg rotation prior (README \"Pose refinement with a rotation prior\"), flow-to-depth; so the network "
      "sees the real errors of the proposals. **Held out, never trained on or used for model selection:** 7-Scenes "
      "redkitchen 200-299 and ICL-NUIM 150-210. Validation (never trained on; it monitors the run, whose final weights are used, and is "
      f"what runs are compared on, never the held-out frames): {data['validation']}. The exported data lives outside the repository's "
      f"tracked files (`{os.path.dirname(os.path.abspath(args.run.rstrip('/'))).rsplit('/runs', 1)[0]}/`); no 7-Scenes data is committed.\n")
    w("Licence note: the weights were trained on 7-Scenes frames, whose terms allow non-commercial research use only; "
      "treat the model under the same restriction.\n")

    w("## Input contract (binding: `src/fusion/onnx.rs`)\n")
    w("- Network resolution: the image box-averaged in 2x2 blocks (`downsample` 2, the resolution it was trained at; edge "
      "blocks hold fewer pixels), padded below/right to a multiple of 16 (`pad_multiple`). flowdepth's `--fusion-downsample N` "
      "runs it at another; the README's \"Network resolution\" measures accuracy and latency at 1-4 (2 is the best trade).")
    w("- `rgb` 1x3xHxW: R/255, G/255, B/255, padding replicates the edge.")
    w("- `proposals` 1x8xHxW: per slot k, channel 2k = ln(d_k) - ln(s) (the confidence-weighted mean of ln d over the "
      "block's pixels with depth), channel 2k+1 = c_k (the block's mean confidence); 0 where there is no depth and in the padding.")
    w("- s = the median depth of the slots' pixels with confidence >= 0.5 (>= 0.05 if none; 1 without any proposal). "
      "Training uses the same rule, s = 1 for samples with every slot dropped, so the RGB-only output is metric depth "
      "as far as the network has learnt the scene's scale from its appearance.")
    if config["inputs"].get("log_s"):
        w(f"- `{config['inputs']['log_s']}` 1x1 (sidecar `inputs.log_s`): ln s itself (0 without proposals). The proposal channels "
          "are relative to s; this input lets the network judge and correct the absolute scale (older two-input models have no "
          "`inputs.log_s` and flowdepth then passes only rgb and proposals).")
    w("- Outputs: `log_depth` = ln D - ln s; `log_scale` = ln b of a Laplace distribution of ln D. flowdepth crops the "
      "padding, resizes both bilinearly to the image, D = s exp(log_depth), confidence = 1 - exp(-tau / b) with tau = 0.1: "
      "the probability that |ln D - ln D_true| < 0.1 under the network's distribution.")
    w("- Flip average (flowdepth's default, `--fusion-flip-average false` turns it off): the network runs twice, on the inputs "
      "above and on their mirror image (the reduced planes reversed left-right, then padded), the second output is mirrored "
      "back, and the mean of the two `log_depth` and of the two b is used; the network was trained with horizontal flips, "
      "so both runs are in its training distribution. It costs a second network run.")
    w("- Slots: flow proposals first (by increasing baseline), then external ones, packed (as `src/pipeline.rs` fills them); "
      "the network was also trained with flow at slots 0-1 and external at 2-3 with gaps (samples with at most 2 flow "
      "proposals), so either convention works" + ("; with up to 4 flow proposals (`sources_per_side` 2), the longest-baseline "
      "ones giving way to external ones (the pipeline instead drops the second source of the side that has more; the export's "
      "slots do not say which side a proposal came from)." if per_side == 2 else "."))
    if probe:
        w("- Checked against the Rust code: `training/probe_rust.py` runs a probe model and this model through "
          "`flowdepth estimate --fusion onnx` on a 161x121 window with 2 flow + 2 external slots and compares with the numpy "
          "implementation (`training/contract.py`): " + "; ".join(
              f"{r['check']}: max relative depth difference {r['depth_rel_max']:.1e}, max confidence difference {r['conf_abs_max']:.1e}" for r in probe) + ".")
    w("")

    net = prov["network"]
    w("## Architecture\n")
    w(f"SfMLearner's single-view depth network shape (the paper's choice): an encoder-decoder with skip connections and "
      f"multi-scale prediction, slimmed for the latency budget: 5 levels (4 stride-2 downsamplings), widths {net['widths']}, "
      f"two 3x3 convolutions + {net['activation']} per encoder level, nearest upsampling + 3x3 convolution, concatenated skip, "
      f"3x3 convolution per decoder level; depth heads at 1/8, 1/4, 1/2 (training only) and full network resolution; "
      f"{net['parameters']} parameters. The depth head predicts a residual on the confidence-weighted mean of the slots' "
      f"log-depths (0 where no slot has depth) plus a global correction g per image: an MLP (hidden 64, ReLU) of the global "
      f"average of the 1/16 bottleneck features and ln s, added to every log-depth, so the network can learn a scene's metric "
      f"scale from its appearance and pull the proposals' scale (set by the noisy translation) towards it; a small head "
      f"(3x3 conv to 8 channels, 3x3 conv) gives the local ln b_local, the global MLP also gives ln b_g (the image's scale "
      f"uncertainty), and ln b = ln(b_local + b_g), each clamped to [-7, 3].\n")

    w("## Loss and training\n")
    w(f"- {prov['loss']}: at each of the 4 output scales (upsampled to the network resolution) the mean L1 of "
      "ln D - ln D_gt over pixels with ground truth, half of it after removing each image's median log-ratio "
      "(the proposals carry global scale errors from the injected translation noise: the refinement keeps |t|, so 5 cm on a "
      "12 cm baseline scales a proposal by up to ~40%; with the plain L1 that per-image offset "
      "sets the sign of every pixel's gradient; the metric half trains the global correction g); plus 0.5 / 2^scale x the edge-aware smoothness of the disparity "
      "(|4-neighbour Laplacian of 1/D|, 1/D normalised by its image mean, weighted by exp(-10 |image gradient|)); plus "
      "0.1 x the Laplace NLL |ln D - ln D_gt| / b + ln b with ln D detached (the uncertainty learns the depth's errors).")
    w("- Ground truth at network resolution: the mean of the valid depths of each 2x2 block (0 if none).")
    w("- Slot dropout: each flow slot kept with p = 0.8; with p = 0.1 every slot is dropped (RGB only).")
    w("- Simulated external proposals (p = 0.5 one, of which 30% two): the ground truth x a global scale U(0.8, 1.25) "
      "(log-uniform), box blur of radius 0-2 (network pixels), multiplicative noise up to 10% (per pixel or smooth), "
      "0-40% cut out in rectangles; half with no confidence map (then 0.5 where there is depth, the Rust "
      "`DEFAULT_EXTERNAL_CONFIDENCE`), half with a confidence that knows the local (not the global) error, imperfectly.")
    w("- Augmentation: horizontal flips, colour jitter (brightness, contrast, saturation 0.8-1.2, gamma 0.85-1.15); real frames "
      "(240x320 at network resolution) as random 128x160 crops, synthetic ones whole (padded to 16 like the contract). "
      "Batches of 4 from one size group: 7-Scenes 40%, ICL-NUIM 25%, synthetic rooms 15%, synthetic streets 20%.\n")

    w("## Results of this run\n")
    w(f"Final training losses (mean of the last 5% of logged steps): total {fmt(tr['total'])}, L1 ln-depth {fmt(tr['l1'])}, "
      f"smoothness {fmt(tr['smooth'])}, Laplace NLL {fmt(tr['nll'])}.\n")
    if val:
        w("Validation (monitoring frames from the training range, network resolution, metric: D = s exp(log_depth) against the "
          "reduced ground truth, s = 1 for RGB only; and median-scaled):\n")
        w("| input | L1 ln-depth | Laplace NLL | abs_rel | abs_rel (median-scaled) |\n|---|---|---|---|---|")
        for k in ("flow", "flow+external", "rgb_only"):
            if k in val:
                w(f"| {k} | {fmt(val[k]['l1'])} | {fmt(val[k]['nll'], 3)} | {fmt(val[k]['abs_rel'])} | {fmt(val[k].get('abs_rel_med'))} |")
        w("")
    if held:
        w(f"### Held-out pre-check (Python, not the benchmark)\n")
        w(f"`training/eval_heldout.py`: {held['targets']} targets of 7-Scenes redkitchen 200-299 (every 5th frame, sources among "
          "200-299 only, exported like the training data: source poses perturbed by up to 1 deg / 5 cm, refined with the 1 deg rotation prior), fused at full "
          "resolution exactly as flowdepth does, scored against the full-resolution ground truth (valid in (1e-3, 10) m). "
          "External: the recipe of `flowdepth bench fusion` (GT x U(0.85, 1.15), 7x7 box blur, 5% noise, 20% cut out, "
          "confidence 0.5). Used only to report, never for training or selection.\n")
        w("| row | abs_rel | rmse | a1 | abs_rel (median-scaled) | a1 (median-scaled) |\n|---|---|---|---|---|---|")
        names = {"best_proposal": f"best single proposal (conf >= 0.5 px only, coverage {100 * held['best_proposal_coverage_median']:.0f}%)",
                 "network": "network (flow proposals)", "network+external": "network + external (simulated)",
                 "network_rgb_only": "network, RGB only (s = 1)"}
        for k, label in names.items():
            r = held["rows"].get(k, {})
            m, s = r.get("metric", {}), r.get("median", {})
            w(f"| {label} | {fmt(m.get('abs_rel'))} | {fmt(m.get('rmse'))} | {fmt(m.get('a1'))} | {fmt(s.get('abs_rel'))} | {fmt(s.get('a1'))} |")
        w("\nNetwork (flow proposals), mean abs_rel by decile of fused confidence (low to high), pre-check: "
          + ", ".join(f"{x:.3f}" for x in held["confidence_deciles_abs_rel"])
          + f" (monotonically falling: {'yes' if held['deciles_monotonic'] else 'no'}).\n")
    lat = check.get("latency")
    if lat:
        w("### Latency (ONNX Runtime, Python)\n")
        w(f"ONNX Runtime {check.get('onnxruntime')}, CPU, {lat['threads']} intra-op threads, one network run (inputs ready), "
          f"median of {next(v for k, v in lat.items() if isinstance(v, dict))['runs']} after 3 warm-up runs; load average at the time "
          f"{', '.join(f'{x:.1f}' for x in lat['load_average'])} (shared machine).\n")
        w("| network input | median ms | min ms | p90 ms |\n|---|---|---|---|")
        for k, v in lat.items():
            if isinstance(v, dict):
                w(f"| {k} | {v['median_ms']} | {v['min_ms']} | {v['p90_ms']} |")
        w("")
    if "torch_parity_max_abs" in check:
        w(f"ONNX Runtime vs torch on the same inputs: max |difference| {check['torch_parity_max_abs']:.1e}.\n")

    L.extend(bench_sections(args.bench_fusion, args.bench_pipeline))
    w("## Limitations\n")
    w("- Metric accuracy is bounded by the pose noise: with |t| kept by the refinement, a translation error scales a proposal; "
      "the network takes the consensus of the slots (and of an external proposal) and its global head corrects the scale "
      "towards what it learnt of the scene from its appearance (the held-out 7-Scenes frames are of the same redkitchen scene "
      "as the training frames 0-199, as the issue prescribes), so on unseen scenes expect larger metric (scale) errors than "
      "here: compare the median-scaled columns.")
    w("- Trained on one indoor scene of 7-Scenes, one synthetic living room and procedural scenes: expect weaker results on "
      "other real scenes, outdoors in particular (no real outdoor training data with ground truth here).")
    w("- The RGB-only output (s = 1) is metric only as far as the network learnt the scale of scenes like the training ones "
      "from their appearance; on other scenes read it as depth up to scale (median-scaled columns).")
    with open(args.out, "w") as f:
        f.write("\n".join(L) + "\n")


if __name__ == "__main__":
    main()
