#!/usr/bin/python3
"""Trains the fusion network (paper sec. III-C) on a `flowdepth export-fusion-data` folder
and writes `fusion.onnx`, its sidecar `fusion.json` and the loss curve `fusion_loss.png`.

    /usr/bin/python3 training/train_fusion.py --data out/fusion-data/train --out models \
        --run out/fusion-data/runs/main --steps 30000 --seed 1 --threads 2

Everything follows the tensor contract of `src/fusion/onnx.rs` (numpy implementation:
`contract.py`, checked against the Rust code by `probe_rust.py`): the network sees the
image and the proposal slots at half resolution (box-averaged 2x2 blocks; for a slot the
confidence-weighted mean of ln d and the block's mean confidence), log-depths relative to
the scale s (the median depth of the slots' pixels with confidence >= 0.5, else >= 0.05,
else 1: a sample with every slot dropped has s = 1, exactly as in Rust, so the RGB-only
network must predict metric depth), ln s itself as the third input `log_s` (the network's
global head uses it to correct the proposals' absolute scale), and it is trained against
the ground truth reduced the same way (mean of the valid depths of a block).

Loss (paper: lambda_d = 1, lambda_s = 0.5): at each of the 4 output scales (upsampled to
the network resolution), the mean L1 of ln D - ln D_gt over pixels with ground truth plus
0.5 / 2^scale x the edge-aware smoothness of the disparity (|Laplacian of 1/D|, 1/D
normalised by its mean, weighted by exp(-10 |image gradient|)); plus, for the uncertainty
output, 0.1 x the Laplace negative log-likelihood |ln D - ln D_gt| / b + ln b (ln D
detached: the uncertainty is learnt from the depth's errors, it does not reshape them), so
that 1 - exp(-tau / b) is the probability that |ln D - ln D_gt| < tau.

Training-time input simulation: random slot dropout (each flow slot kept with p = 0.8;
with p = 0.1 every slot is dropped: the RGB-only case), simulated external proposals (the
ground truth with a global scale error x U(0.8, 1.25), blur, multiplicative noise and holes;
half of them without a confidence map, i.e. the Rust default 0.5), and slot placement as
the Rust pipeline packs them (flow proposals first, then external ones) or, with p = 0.25,
at fixed positions (flow 0-1, external 2-3) so both conventions work. Augmentation:
horizontal flips and colour jitter. Fixed seeds (random, numpy, torch).
"""

import argparse
import json
import math
import os
import platform
import random
import resource
import subprocess
import sys
import time

import numpy as np
import torch
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
import contract as C  # noqa: E402
from fusion_net import DEFAULT_WIDTHS, ExportWrapper, FusionNet, parameter_count  # noqa: E402
from splits import VAL_ICL_FROM, VAL_SEVEN_SCENES_FROM, VAL_SYNTHETIC_EVERY, is_validation  # noqa: E402

DOWNSAMPLE = 2
PAD_MULTIPLE = 16
CONFIDENCE_TAU = 0.1
SMOOTH_WEIGHT = 0.5
NLL_WEIGHT = 0.1
EDGE_ALPHA = 10.0
SCALES = 4
# Weight of the scale-invariant part of the depth loss (see losses()).
SCALE_INVARIANT_WEIGHT = 0.5
# Training crops of the real frames (network resolution 240 x 320); smaller images whole.
CROP = (128, 160)
# ln(d) histogram bins for the scale s of samples with a simulated external proposal.
HIST_LO, HIST_HI, HIST_BINS = -7.0, 7.0, 5600
HIST_EDGES = np.linspace(HIST_LO, HIST_HI, HIST_BINS + 1)
# Probabilities of the input simulation.
P_KEEP_FLOW = 0.8
P_DROP_ALL = 0.1
P_EXTERNAL = 0.5
P_SECOND_EXTERNAL = 0.3
P_FIXED_PLACEMENT = 0.25
P_NO_CONFIDENCE = 0.5
# Sampling weights of the size groups.
GROUP_WEIGHTS = {"seven_scenes": 0.40, "icl_nuim": 0.25, "synthetic_indoor": 0.15, "synthetic_outdoor": 0.20}


# ----------------------------------------------------------------------------- data


def histogram(log_values):
    return np.histogram(log_values, bins=HIST_EDGES)[0].astype(np.int64)


def median_from_histogram(counts):
    """Upper median (index n/2) of the values behind a histogram of ln d, interpolated
    within its bin; None when empty."""
    n = int(counts.sum())
    if n == 0:
        return None
    k = n // 2
    cum = np.cumsum(counts)
    b = int(np.searchsorted(cum, k, side="right"))
    before = cum[b - 1] if b > 0 else 0
    frac = (k - before + 0.5) / counts[b]
    return float(math.exp(HIST_EDGES[b] + frac * (HIST_EDGES[1] - HIST_EDGES[0])))


def load_sample(root, entry):
    """One export sample at network resolution, with what the per-step simulation needs."""
    sid, h, w = entry["id"], entry["height"], entry["width"]
    rgb = np.asarray(Image.open(os.path.join(root, sid, "rgb.png")).convert("RGB"))
    gt = np.load(os.path.join(root, sid, "gt.npy")).astype(np.float32)
    slots = C.read_npy_slots(os.path.join(root, sid, "slots.npy"), h, w)
    used = [k for k in range(C.SLOTS) if (slots[k, 0] > 0).any()]
    flow = []
    hists = []
    for k in used:
        d, c = slots[k, 0], slots[k, 1]
        ld, cf = C.reduce_slot_log(d, c, DOWNSAMPLE)
        flow.append((ld, cf))
        hists.append({t: histogram(np.log(d[(d > 0) & (c >= t)])) for t in C.SCALE_THRESHOLDS})
    exact = {}
    for mask in range(1, 1 << len(used)):
        subset = tuple(i for i in range(len(used)) if mask >> i & 1)
        s = C.proposal_scale([(slots[used[i], 0], slots[used[i], 1]) for i in subset])
        exact[subset] = 1.0 if s is None else s
    return {
        "id": sid,
        "source": entry["source"],
        "rgb": C.reduce_rgb(rgb, DOWNSAMPLE),
        "gt": C.reduce_gt(gt, DOWNSAMPLE),
        "flow": flow,
        "hists": hists,
        "exact_s": exact,
    }


def group_of(sample):
    if sample["source"] != "synthetic":
        return sample["source"]
    return "synthetic_outdoor" if sample["rgb"].shape[1] < sample["rgb"].shape[2] / 2 else "synthetic_indoor"


def box_blur_valid(plane, valid, radius):
    """Mean of the valid values in a (2r+1)^2 window (the plane itself where r = 0)."""
    if radius == 0:
        return plane.copy()
    k = 2 * radius + 1
    pv = np.pad(plane * valid, radius)
    pw = np.pad(valid.astype(np.float32), radius)
    cs = lambda a: np.cumsum(np.cumsum(np.pad(a, ((1, 0), (1, 0))), 0), 1)  # noqa: E731
    sv, sw = cs(pv), cs(pw)
    h, w = plane.shape
    box = lambda s: s[k:k + h, k:k + w] - s[:h, k:k + w] - s[k:k + h, :w] + s[:h, :w]  # noqa: E731
    num, den = box(sv), box(sw)
    return np.where(den > 0, num / np.maximum(den, 1e-12), 0).astype(np.float32)


def smooth_noise(rng, h, w, cells):
    """A smooth random field in [-1, 1] (bilinear upsampling of a coarse grid)."""
    coarse = rng.uniform(-1, 1, (cells + 1, cells + 1)).astype(np.float32)
    return C.resize_bilinear(coarse, h, w)


def simulated_external(rng, gt):
    """A depth map "from another method" at network resolution: the ground truth with a
    global scale error, blur, multiplicative noise and holes; and its confidence map (None:
    the caller gives the Rust default 0.5 where there is depth)."""
    h, w = gt.shape
    valid = gt > 0
    scale = math.exp(rng.uniform(math.log(0.8), math.log(1.25)))
    ext = box_blur_valid(gt, valid, int(rng.integers(0, 3)))
    amp = rng.uniform(0.0, 0.1)
    if rng.random() < 0.5:
        noise = 1.0 + amp * rng.uniform(-1, 1, (h, w)).astype(np.float32)
    else:
        noise = np.exp(amp * smooth_noise(rng, h, w, int(rng.integers(2, 8))))
    ext = ext * noise * scale
    ext[~valid] = 0
    holes = np.zeros((h, w), bool)
    target = rng.uniform(0.0, 0.4)
    while holes.mean() < target:
        rh, rw = int(rng.integers(h // 10, h // 3 + 1)), int(rng.integers(w // 10, w // 3 + 1))
        y, x = int(rng.integers(0, h - rh + 1)), int(rng.integers(0, w - rw + 1))
        holes[y:y + rh, x:x + rw] = True
    ext[holes] = 0
    if rng.random() < P_NO_CONFIDENCE:
        return ext.astype(np.float32), None
    # A confidence that knows the local errors (not the global scale), imperfectly.
    has = ext > 0
    err = np.abs(np.log(np.where(has, ext, 1) / scale) - np.log(np.where(has, gt, 1)))
    conf = np.exp(-err / rng.uniform(0.02, 0.2)) * rng.uniform(0.6, 1.0)
    conf = np.clip(conf + rng.normal(0, 0.1, (h, w)), 0, 1).astype(np.float32)
    return ext.astype(np.float32), np.where(has, conf, 0).astype(np.float32)


def make_input(sample, rng, train=True, config=None):
    """The network input of one sample: (rgb 3xHxW, proposals 8xHxW, gt_log 1xHxW, mask,
    ln s 1), padded to a multiple of PAD_MULTIPLE as the contract pads (rgb replicates the
    edge, proposals and ground truth are 0 there).

    `config` fixes the simulation for validation: dict(keep=[...], externals=n, seed)."""
    nflow = len(sample["flow"])
    if config is None:
        drop_all = rng.random() < P_DROP_ALL
        keep = [i for i in range(nflow) if not drop_all and rng.random() < P_KEEP_FLOW]
        n_ext = 0
        if not drop_all and rng.random() < P_EXTERNAL:
            n_ext = 2 if rng.random() < P_SECOND_EXTERNAL else 1
        # Flow at slots 0-1 and externals at 2-3 with gaps: only where a sample has at most
        # 2 flow proposals.
        fixed = nflow <= 2 and rng.random() < P_FIXED_PLACEMENT
    else:
        keep, n_ext, fixed = config["keep"], config["externals"], False
        keep = [i for i in keep if i < nflow]
    # The flow proposals (by increasing baseline) beyond what the external ones leave free
    # give way, the longest baselines first: close to the pipeline's rule (`Sources::limit`
    # drops second sources only), which needs the sides the export's slots do not record.
    keep = keep[:C.SLOTS - n_ext]
    gt = sample["gt"]
    h, w = gt.shape
    externals = []
    for _ in range(n_ext):
        d, c = simulated_external(rng, gt)
        c = np.where(d > 0, C.DEFAULT_EXTERNAL_CONFIDENCE, 0).astype(np.float32) if c is None else c
        externals.append((d, c))
    # Slot positions.
    if fixed:
        flow_pos = keep
        ext_pos = [2 + j for j in range(n_ext)]
    else:
        flow_pos = list(range(len(keep)))
        ext_pos = [len(keep) + j for j in range(n_ext)]
    # The scale s.
    if not keep and not externals:
        s = 1.0  # as Rust: no proposal, s = 1 (the network sees ln s = 0 and must know the scale)
    elif not externals:
        s = sample["exact_s"][tuple(keep)]
    else:
        s = None
        for t in C.SCALE_THRESHOLDS:
            counts = sum((sample["hists"][i][t] for i in keep), np.zeros(HIST_BINS, np.int64))
            for d, c in externals:
                m = (d > 0) & (c >= t)
                counts = counts + 4 * histogram(np.log(d[m]))
            s = median_from_histogram(counts)
            if s is not None:
                break
        s = 1.0 if s is None else s
    ln_s = np.float32(math.log(s))
    prop = np.zeros((2 * C.SLOTS, h, w), np.float32)
    for i, pos in zip(keep, flow_pos):
        ld, cf = sample["flow"][i]
        prop[2 * pos] = np.where(cf > 0, ld - ln_s, 0)
        prop[2 * pos + 1] = cf
    for (d, c), pos in zip(externals, ext_pos):
        prop[2 * pos] = np.where((d > 0) & (c > 0), np.log(np.where(d > 0, d, 1)) - ln_s, 0)
        prop[2 * pos + 1] = np.where(d > 0, c, 0)
    rgb = sample["rgb"].copy()
    mask = gt > 0
    gt_log = np.where(mask, np.log(np.where(mask, gt, 1)) - ln_s, 0).astype(np.float32)
    if train:
        if rng.random() < 0.5:
            rgb, prop, gt_log, mask = rgb[:, :, ::-1], prop[:, :, ::-1], gt_log[:, ::-1], mask[:, ::-1]
        rgb = colour_jitter(rng, rgb)
    if train and (h > CROP[0] or w > CROP[1]) and h >= CROP[0] and w >= CROP[1]:
        y, x = int(rng.integers(0, h - CROP[0] + 1)), int(rng.integers(0, w - CROP[1] + 1))
        win = (slice(None), slice(y, y + CROP[0]), slice(x, x + CROP[1]))
        rgb, prop, gt_log, mask = rgb[win], prop[win], gt_log[win[1:]], mask[win[1:]]
        h, w = CROP
    ph, pw = -(-h // PAD_MULTIPLE) * PAD_MULTIPLE, -(-w // PAD_MULTIPLE) * PAD_MULTIPLE
    rgb = np.stack([C.pad(np.ascontiguousarray(ch), ph, pw, True) for ch in rgb])
    prop = np.stack([C.pad(np.ascontiguousarray(ch), ph, pw, False) for ch in prop])
    gt_log = C.pad(np.ascontiguousarray(gt_log), ph, pw, False)[None]
    mask = C.pad(np.ascontiguousarray(mask).astype(np.float32), ph, pw, False)[None]
    return rgb.astype(np.float32), prop, gt_log, mask, np.array([ln_s], np.float32)


def colour_jitter(rng, rgb):
    brightness = rng.uniform(0.8, 1.2)
    contrast = rng.uniform(0.8, 1.2)
    saturation = rng.uniform(0.8, 1.2)
    gamma = rng.uniform(0.85, 1.15)
    x = np.clip(rgb, 0, 1) ** gamma * brightness
    mean = x.mean()
    x = (x - mean) * contrast + mean
    grey = x.mean(axis=0, keepdims=True)
    x = (x - grey) * saturation + grey
    return np.clip(x, 0, 1).astype(np.float32)


def batch(samples, rng, train=True, configs=None):
    items = [make_input(s, rng, train, None if configs is None else configs[i]) for i, s in enumerate(samples)]
    rgb, prop, gt_log, mask, log_s = [torch.from_numpy(np.stack([it[j] for it in items])) for j in range(5)]
    return rgb, prop, log_s, gt_log, mask


# ----------------------------------------------------------------------------- loss


def smoothness(log_depth, rgb):
    """Edge-aware |Laplacian| of the disparity 1/D (normalised by its mean per image)."""
    disp = torch.exp(-log_depth)
    disp = disp / disp.mean(dim=(2, 3), keepdim=True).clamp(min=1e-6)
    lap = 4 * disp[:, :, 1:-1, 1:-1] - disp[:, :, :-2, 1:-1] - disp[:, :, 2:, 1:-1] - disp[:, :, 1:-1, :-2] - disp[:, :, 1:-1, 2:]
    gx = (rgb[:, :, 1:-1, 2:] - rgb[:, :, 1:-1, :-2]).abs().mean(dim=1, keepdim=True)
    gy = (rgb[:, :, 2:, 1:-1] - rgb[:, :, :-2, 1:-1]).abs().mean(dim=1, keepdim=True)
    return (lap.abs() * torch.exp(-EDGE_ALPHA * (gx + gy) / 2)).mean()


def image_median(x, mask):
    """Per image, the median of x over the mask (0 without mask), detached."""
    out = []
    for xi, mi in zip(x.detach(), mask):
        v = xi[mi > 0]
        out.append(v.median() if v.numel() else torch.zeros(()))
    return torch.stack(out).view(-1, 1, 1, 1)


def depth_l1(ld, gt_log, mask, n):
    """The paper's L1 of ln D - ln D_gt, mixed with its scale-invariant part (the same L1
    after removing each image's median log-ratio): the training proposals carry global
    scale errors from the injected pose noise (|t| is a gauge of the refinement, so 5 cm of
    noise on a 12 cm baseline scales a proposal by up to ~40%) that no input reveals; with
    the plain L1 that per-image offset sets the sign of every pixel's gradient and hides
    the structure. The metric part still teaches the consensus of the slots' scales."""
    err = ld - gt_log
    metric = (err.abs() * mask).sum() / n
    invariant = ((err - image_median(err, mask)).abs() * mask).sum() / n
    return (1 - SCALE_INVARIANT_WEIGHT) * metric + SCALE_INVARIANT_WEIGHT * invariant


def losses(net, rgb, prop, log_s, gt_log, mask):
    log_depth, log_scale, coarse = net(rgb, prop, log_s, all_scales=True)
    n = mask.sum().clamp(min=1)
    terms = {"depth": 0.0, "smooth": 0.0}
    for i, ld in enumerate([log_depth] + coarse[::-1]):
        terms["depth"] = terms["depth"] + depth_l1(ld, gt_log, mask, n) / SCALES
        terms["smooth"] = terms["smooth"] + smoothness(ld, rgb) / (2 ** i) / SCALES
    err = (log_depth.detach() - gt_log).abs()
    nll = ((err * torch.exp(-log_scale) + log_scale) * mask).sum() / n
    l1 = ((log_depth - gt_log).abs() * mask).sum() / n
    total = terms["depth"] + SMOOTH_WEIGHT * terms["smooth"] + NLL_WEIGHT * nll
    return total, {"total": float(total), "l1": float(l1), "smooth": float(terms["smooth"]), "nll": float(nll)}


# ----------------------------------------------------------------------------- validation

VAL_CONFIGS = {
    "flow": {"keep": [0, 1, 2, 3], "externals": 0},
    "flow+external": {"keep": [0, 1, 2, 3], "externals": 1},
    "rgb_only": {"keep": [], "externals": 0},
}


@torch.no_grad()
def validate(net, val, seed):
    """Fixed inputs (seeded): per configuration, the loss terms and the abs_rel of
    D = s exp(log_depth) against the reduced ground truth, metric (`abs_rel`; s = 1 for
    rgb_only, as in Rust) and median-scaled (`abs_rel_med`)."""
    net.eval()
    out = {}
    for name, cfg in VAL_CONFIGS.items():
        rng = np.random.default_rng(seed)
        acc = {"l1": 0.0, "nll": 0.0, "abs_rel": 0.0, "abs_rel_med": 0.0}
        for s in val:
            rgb, prop, log_s, gt_log, mask = batch([s], rng, train=False, configs=[cfg])
            ld, lb = net(rgb, prop, log_s)
            m = mask > 0
            n = m.sum().clamp(min=1)
            err = (ld - gt_log).abs()
            acc["l1"] += float(err[m].sum() / n)
            acc["nll"] += float(((err * torch.exp(-lb) + lb)[m]).sum() / n)
            pred, gt = ld[m], gt_log[m]
            acc["abs_rel"] += float((torch.exp(pred - gt) - 1).abs().mean())
            acc["abs_rel_med"] += float((torch.exp(pred - pred.median() - gt + gt.median()) - 1).abs().mean())
        out[name] = {k: v / max(len(val), 1) for k, v in acc.items()}
    net.train()
    return out


# ----------------------------------------------------------------------------- main


def git_state():
    def run(*cmd):
        try:
            return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return None

    commit = run("git", "rev-parse", "HEAD")
    status = run("git", "status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": bool(status), "modified": status.splitlines() if status else []}


def export_onnx(net, path):
    net = net.to(memory_format=torch.contiguous_format)
    net.eval()
    wrapper = ExportWrapper(net)
    dummy = (torch.rand(1, 3, 64, 96), torch.zeros(1, 8, 64, 96), torch.zeros(1, 1))
    axes = {"rgb": {2: "height", 3: "width"}, "proposals": {2: "height", 3: "width"},
            "log_depth": {2: "height", 3: "width"}, "log_scale": {2: "height", 3: "width"}}
    tmp = path + ".tmp"
    torch.onnx.export(wrapper, dummy, tmp, opset_version=17, input_names=["rgb", "proposals", "log_s"],
                      output_names=["log_depth", "log_scale"], dynamic_axes=axes, do_constant_folding=True)
    os.replace(tmp, path)


def plot_losses(log, path, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in log["train"]]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for key, label in [("total", "total"), ("l1", "L1 ln-depth (scale 0)")]:
        ax[0].plot(steps, [r[key] for r in log["train"]], label=f"train {label}")
    for name in VAL_CONFIGS:
        ax[0].plot([r["step"] for r in log["val"]], [r[name]["l1"] for r in log["val"]], "o-", ms=3, label=f"val L1, {name}")
    ax[0].set_xlabel("step")
    ax[0].set_ylabel("loss")
    ax[0].set_yscale("log")
    ax[0].legend(fontsize=7)
    ax[0].grid(alpha=0.3)
    ax[1].plot(steps, [r["nll"] for r in log["train"]], label="train Laplace NLL")
    for name in VAL_CONFIGS:
        ax[1].plot([r["step"] for r in log["val"]], [r[name]["nll"] for r in log["val"]], "o-", ms=3, label=f"val NLL, {name}")
    ax[1].set_xlabel("step")
    ax[1].legend(fontsize=7)
    ax[1].grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser(description="Train the fusion network and export it to ONNX.")
    p.add_argument("--data", required=True, help="export-fusion-data folder (index.json)")
    p.add_argument("--out", default=os.path.join(ROOT, "models"), help="where fusion.onnx/.json/_loss.png go")
    p.add_argument("--run", required=True, help="run folder: log, checkpoint, reference outputs")
    p.add_argument("--steps", type=int, default=30000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--lr", type=float, default=7e-4)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--log-every", type=int, default=25)
    p.add_argument("--smoke", action="store_true", help="a few steps on whatever the folder holds (CI)")
    p.add_argument("--data-command", default=None, help="the export command, recorded in the provenance")
    p.add_argument("--train-command", default=None, help="the training/train.sh invocation, recorded in the provenance")
    args = p.parse_args()
    if args.smoke:
        args.val_every = max(1, args.steps // 2)
        args.log_every = 1
        args.warmup = 1

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng(args.seed)
    os.makedirs(args.out, exist_ok=True)
    os.makedirs(args.run, exist_ok=True)

    t0 = time.time()
    index = json.load(open(os.path.join(args.data, "index.json")))
    entries = index["samples"]
    if args.smoke:
        val_entries = entries[-2:]
        train_entries = entries[:-2] or entries
    else:
        val_entries = [e for e in entries if is_validation(e)]
        train_entries = [e for e in entries if not is_validation(e)]
    train = [load_sample(args.data, e) for e in train_entries]
    val = [load_sample(args.data, e) for e in val_entries]
    load_s = time.time() - t0
    groups = {}
    for s in train:
        groups.setdefault(group_of(s), []).append(s)
    names = sorted(groups)
    weights = np.array([GROUP_WEIGHTS.get(g, 0.1) for g in names])
    weights = weights / weights.sum()
    counts = {}
    for e in entries:
        key = e["source"]
        counts.setdefault(key, {"train": 0, "validation": 0})
        counts[key]["validation" if e in val_entries else "train"] += 1
    print(f"loaded {len(train)} training and {len(val)} validation samples in {load_s:.0f} s; groups "
          + ", ".join(f"{g}: {len(groups[g])}" for g in names), flush=True)

    net = FusionNet().to(memory_format=torch.channels_last)
    print(f"FusionNet widths {DEFAULT_WIDTHS}: {parameter_count(net)} parameters", flush=True)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr, betas=(0.9, 0.999))

    def lr_at(step):
        if step < args.warmup:
            return args.lr * (step + 1) / args.warmup
        t = (step - args.warmup) / max(1, args.steps - args.warmup)
        return args.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t)))

    log = {"train": [], "val": []}
    window = []
    t_train = time.time()
    for step in range(args.steps):
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        group = groups[names[int(rng.choice(len(names), p=weights))]]
        picks = [group[int(i)] for i in rng.integers(0, len(group), args.batch)]
        rgb, prop, log_s, gt_log, mask = batch(picks, rng)
        rgb, prop = rgb.contiguous(memory_format=torch.channels_last), prop.contiguous(memory_format=torch.channels_last)
        total, parts = losses(net, rgb, prop, log_s, gt_log, mask)
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        window.append(parts)
        last = step == args.steps - 1
        if (step + 1) % args.log_every == 0 or last:
            mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
            window = []
            elapsed = time.time() - t_train
            log["train"].append({"step": step + 1, "time_s": elapsed, "lr": lr_at(step), **mean})
            print(f"step {step + 1}/{args.steps} {elapsed:6.0f} s lr {lr_at(step):.2e} "
                  + " ".join(f"{k} {v:.4f}" for k, v in mean.items()), flush=True)
        if (step + 1) % args.val_every == 0 or last:
            # Intermediate checks on the real validation frames and a few synthetic ones;
            # the final one on all of them.
            subset = val if last else [s for s in val if s["source"] != "synthetic"] + [s for s in val if s["source"] == "synthetic"][:6]
            v = validate(net, subset, args.seed + 12345)
            log["val"].append({"step": step + 1, **v})
            print(f"  val step {step + 1}: " + "; ".join(f"{k}: L1 {m['l1']:.4f} NLL {m['nll']:.3f} abs_rel {m['abs_rel']:.4f} (med. {m['abs_rel_med']:.4f})" for k, m in v.items()), flush=True)
            with open(os.path.join(args.run, "log.json"), "w") as f:
                json.dump(log, f)
    train_s = time.time() - t_train
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = usage.ru_utime + usage.ru_stime

    torch.save(net.state_dict(), os.path.join(args.run, "fusion.pt"))
    onnx_path = os.path.join(args.out, "fusion.onnx")
    export_onnx(net, onnx_path)
    # Reference outputs for the ONNX parity check (check_onnx.py): two sizes, odd content.
    ref_rng = np.random.default_rng(7)
    ref = {}
    for i, s in enumerate(val[:2] if len(val) >= 2 else val + train[:1]):
        rgb, prop, log_s, gt_log, mask = batch([s], ref_rng, train=False, configs=[VAL_CONFIGS["flow+external"]])
        ld, lb = net(rgb, prop, log_s)
        ref.update({f"rgb{i}": rgb.numpy(), f"proposals{i}": prop.numpy(), f"log_s{i}": log_s.numpy(),
                    f"log_depth{i}": ld.detach().numpy(), f"log_scale{i}": lb.detach().numpy()})
    np.savez(os.path.join(args.run, "reference.npz"), **ref)

    final_train = {k: float(np.mean([r[k] for r in log["train"][-max(1, len(log["train"]) // 20):]])) for k in ("total", "l1", "smooth", "nll")}
    provenance = {
        "what": "flowdepth fusion network (Xie et al., IROS 2020, sec. III-C), trained by training/train_fusion.py",
        "command": " ".join(["/usr/bin/python3", os.path.relpath(os.path.abspath(sys.argv[0]), ROOT)] + sys.argv[1:]),
        "train_sh_command": args.train_command,
        "data": {
            "export": os.path.abspath(args.data),
            "export_provenance": json.load(open(os.path.join(args.data, "export.json"))) if os.path.exists(os.path.join(args.data, "export.json")) else None,
            "export_command": args.data_command,
            "samples": counts,
            "sources": {
                "seven_scenes": "Microsoft 7-Scenes redkitchen frames 0-199 (every frame a target, once per pose-noise draw; non-commercial research use only)",
                "icl_nuim": "Augmented ICL-NUIM livingroom1 frames 0-149 (every frame a target, once per pose-noise draw; CC BY 3.0)",
                "synthetic": "flowdepth's procedural streets and rooms (src/synthetic.rs)",
            },
            "held_out_never_trained_on": "7-Scenes redkitchen 200-299, ICL-NUIM livingroom1 150-210",
            "validation": f"monitoring, and the choice between runs (compare_validation.py): 7-Scenes targets >= {VAL_SEVEN_SCENES_FROM}, ICL-NUIM >= {VAL_ICL_FROM}, every {VAL_SYNTHETIC_EVERY}th synthetic" if not args.smoke else "smoke: the last 2 samples",
        },
        "seed": args.seed,
        "steps": args.steps,
        "batch": args.batch,
        "optimizer": f"Adam lr {args.lr} (warmup {args.warmup}, cosine to 5%), betas 0.9/0.999, grad-norm clip 1",
        "loss": f"L1 ln-depth ({SCALE_INVARIANT_WEIGHT} of it scale-invariant) + {SMOOTH_WEIGHT} x edge-aware disparity Laplacian (4 scales) + {NLL_WEIGHT} x Laplace NLL",
        "network": {"widths": list(DEFAULT_WIDTHS), "parameters": parameter_count(net), "activation": "ReLU"},
        "time_s": {"load": round(load_s, 1), "train": round(train_s, 1), "process_cpu": round(cpu_s, 1),
                   "note": "wall-clock on a 2-core machine shared with other work; process_cpu / threads is the time on 2 dedicated cores"},
        "hardware": {"threads": args.threads, "cpu": platform.processor() or platform.machine(), "torch": torch.__version__},
        "flowdepth_git": git_state(),
        "final_train_losses": final_train,
        "final_validation": log["val"][-1] if log["val"] else None,
        "smoke": args.smoke,
    }
    config = {
        "slots": C.SLOTS,
        "downsample": DOWNSAMPLE,
        "pad_multiple": PAD_MULTIPLE,
        "confidence_tau": CONFIDENCE_TAU,
        "inputs": {"rgb": "rgb", "proposals": "proposals", "log_s": "log_s"},
        "outputs": {"log_depth": "log_depth", "log_scale": "log_scale"},
        "provenance": provenance,
    }
    with open(os.path.join(args.out, "fusion.json"), "w") as f:
        json.dump(config, f, indent=1)
        f.write("\n")
    with open(os.path.join(args.run, "log.json"), "w") as f:
        json.dump(log, f)
    plot_losses(log, os.path.join(args.out, "fusion_loss.png"),
                f"fusion network, seed {args.seed}, {args.steps} steps x batch {args.batch}, {train_s / 60:.0f} min on {args.threads} threads")
    print(json.dumps({"train_s": round(train_s), "cpu_s": round(cpu_s), "final_train": final_train, "final_val": provenance["final_validation"]}), flush=True)


if __name__ == "__main__":
    main()
