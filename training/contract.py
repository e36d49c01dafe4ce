"""The fusion network's tensor contract in numpy: exactly what `src/fusion/onnx.rs` does
(`proposal_scale`, `reduce`, `pad`, `OnnxFusion::reduced`, the mirrored second run and
the output side of `OnnxFusion::fuse`), plus the training-side pieces built on the same reduction (ground
truth at network resolution). Used by training (train_fusion.py), by the ONNX checks and
the held-out evaluation (check_onnx.py, eval_heldout.py), and tested against hand
examples (test_contract.py) and against the Rust binary itself (probe_rust.py).

Numpy only, so it runs with the Debian interpreter (training) and in .venv (evaluation).
"""

import numpy as np

SLOTS = 4
DEFAULT_EXTERNAL_CONFIDENCE = 0.5
SCALE_THRESHOLDS = (0.5, 0.05)


def upper_median(values):
    """The element at index len/2 of the sorted values (Rust `select_nth_unstable(len/2)`:
    the upper median for an even count); None when empty."""
    values = np.asarray(values)
    if values.size == 0:
        return None
    mid = values.size // 2
    return float(np.partition(values, mid)[mid])


def proposal_scale(slots):
    """s of the contract: the median depth of the slots' pixels with confidence >= 0.5
    (>= 0.05 if there are none); None without any such pixel (the caller then uses 1).

    `slots`: a list of (depth, confidence) float32 arrays of the image's size."""
    for threshold in SCALE_THRESHOLDS:
        parts = [d[(d > 0) & (c >= threshold)] for d, c in slots]
        values = np.concatenate(parts) if parts else np.zeros(0, np.float32)
        if values.size:
            return upper_median(values.astype(np.float32))
    return None


def layout(h, w, downsample, pad_multiple):
    """(rh, rw, ph, pw): the reduced size and the padded size."""
    rh, rw = -(-h // downsample), -(-w // downsample)
    ph, pw = -(-rh // pad_multiple) * pad_multiple, -(-rw // pad_multiple) * pad_multiple
    return rh, rw, ph, pw


def _block_sum(plane, f, rh, rw):
    h, w = plane.shape
    padded = np.zeros((rh * f, rw * f), np.float64)
    padded[:h, :w] = plane
    return padded.reshape(rh, f, rw, f).sum(axis=(1, 3))


def reduce(values, weights, f):
    """Box average of f x f blocks with per-pixel weights (edge blocks hold fewer pixels):
    (weighted mean value, 0 where the block has no weight; mean weight over the block's
    pixels). Rust `reduce`."""
    values = np.asarray(values, np.float32)
    weights = np.asarray(weights, np.float32)
    h, w = values.shape
    rh, rw = -(-h // f), -(-w // f)
    vs = _block_sum(values.astype(np.float64) * weights.astype(np.float64), f, rh, rw)
    ws = _block_sum(weights, f, rh, rw)
    count = _block_sum(np.ones((h, w)), f, rh, rw)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(ws > 0, vs / np.where(ws > 0, ws, 1), 0.0)
    return v.astype(np.float32), (ws / count).astype(np.float32)


def pad(plane, ph, pw, replicate):
    """Pads a reduced plane below/right to (ph, pw): edge replication or zeros. Rust `pad`."""
    rh, rw = plane.shape
    if replicate:
        return np.pad(plane, ((0, ph - rh), (0, pw - rw)), mode="edge")
    return np.pad(plane, ((0, ph - rh), (0, pw - rw)), mode="constant")


def reduce_rgb(rgb, f):
    """rgb: H x W x 3 uint8 -> 3 x rh x rw float32 (R/255 ... box-averaged)."""
    h, w, _ = rgb.shape
    ones = np.ones((h, w), np.float32)
    return np.stack([reduce(rgb[:, :, ch].astype(np.float32) / np.float32(255.0), ones, f)[0] for ch in range(3)])


def reduce_slot_log(depth, conf, f):
    """A slot at network resolution before the scale: (confidence-weighted mean of ln d
    over the block's pixels with depth, 0 without; the block's mean confidence, pixels
    without depth counting 0). ln(d) - ln(s) is this mean minus ln(s) where the block has
    weight (the weighted mean of a difference; equal up to float rounding)."""
    valid = np.where(depth > 0, conf, 0).astype(np.float32)
    log = np.where(depth > 0, np.log(np.where(depth > 0, depth, 1).astype(np.float32)), 0).astype(np.float32)
    return reduce(log, valid, f)


def network_inputs(rgb, slots, downsample, pad_multiple, flip=False):
    """The two input tensors and s, exactly as Rust `OnnxFusion::reduced` and
    `Reduced::padded` build them; `flip`: the reduced planes mirrored left-right before
    the padding (the second run of the flip average).

    rgb: H x W x 3 uint8; slots: list (<= 4) of (depth, conf) float32 H x W.
    Returns (rgb 1x3xPHxPW, proposals 1x8xPHxPW, s)."""
    h, w, _ = rgb.shape
    f = downsample
    rh, rw, ph, pw = layout(h, w, downsample, pad_multiple)
    orient = (lambda plane: plane[:, ::-1]) if flip else (lambda plane: plane)  # noqa: E731
    ones = np.ones((h, w), np.float32)
    rgb_in = np.stack([pad(orient(reduce(rgb[:, :, ch].astype(np.float32) / np.float32(255.0), ones, f)[0]), ph, pw, True) for ch in range(3)])
    s = proposal_scale(slots)
    s = np.float32(1.0 if s is None else s)
    ln_s = np.log(s)
    planes = []
    for k in range(SLOTS):
        if k < len(slots):
            d, c = slots[k]
            valid = np.where(d > 0, c, 0).astype(np.float32)
            log = np.where(d > 0, np.log(np.where(d > 0, d, 1).astype(np.float32)) - ln_s, 0).astype(np.float32)
            ld, cf = reduce(log, valid, f)
            planes += [pad(orient(ld), ph, pw, False), pad(orient(cf), ph, pw, False)]
        else:
            planes += [np.zeros((ph, pw), np.float32)] * 2
    return rgb_in[None].astype(np.float32), np.stack(planes)[None].astype(np.float32), float(s)


def session(ort, model, threads):
    """An ONNX Runtime CPU session of `model` with `threads` intra-op threads, run
    sequentially (as flowdepth's sessions); `ort` is the onnxruntime module (contract.py
    itself imports numpy only)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def feed(config, x_rgb, x_prop, s):
    """The ONNX Runtime feed of a model with sidecar `config`: rgb and proposals, and where
    the sidecar names `inputs.log_s` (newer models), ln s as a 1 x 1 tensor (Rust
    `OnnxFusion::fuse`)."""
    inputs = config["inputs"]
    out = {inputs["rgb"]: x_rgb, inputs["proposals"]: x_prop}
    if inputs.get("log_s"):
        out[inputs["log_s"]] = np.array([[np.log(np.float32(s))]], np.float32)
    return out


def fuse(session, config, rgb, slots, flip_average=True):
    """Fused (depth, confidence) at the image's size, as Rust `OnnxFusion::fuse` makes them
    with `session` (an ONNX Runtime session of the model with sidecar `config`):
    with `flip_average` (flowdepth's default) the network also runs on the mirrored input,
    and the mean of the two log-depths and of the two Laplace scales b is used."""
    h, w, _ = rgb.shape
    f, pm = config["downsample"], config["pad_multiple"]
    rh, rw, _, _ = layout(h, w, f, pm)
    names = [config["outputs"]["log_depth"], config["outputs"]["log_scale"]]

    def run(flip):
        x_rgb, x_prop, s = network_inputs(rgb, slots, f, pm, flip)
        ld, lb = (np.asarray(o).reshape(o.shape[-2:])[:rh, :rw] for o in session.run(names, feed(config, x_rgb, x_prop, s)))
        return (ld[:, ::-1], lb[:, ::-1], s) if flip else (ld, lb, s)

    ld, lb, s = run(False)
    if flip_average:
        ld2, lb2, _ = run(True)
        ld = np.float32(0.5) * (ld + ld2)
        lb = np.log(np.float32(0.5) * (np.exp(np.clip(lb, -30, 30)) + np.exp(np.clip(lb2, -30, 30))))
    return outputs_to_depth(ld.astype(np.float32), lb.astype(np.float32), s, h, w, f, config["confidence_tau"])


def taps(n_out, n_in):
    """Rust `Tap::new` for every output index: (i0, i1, f) arrays."""
    pos = np.clip((np.arange(n_out, dtype=np.float64) + 0.5) * n_in / n_out - 0.5, 0.0, n_in - 1)
    i0 = np.floor(pos).astype(np.int64)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, (pos - i0).astype(np.float32)


def resize_bilinear(plane, nh, nw):
    """Rust `grid::resize_bilinear`: half-pixel centres, edges clamped."""
    plane = np.asarray(plane, np.float32)
    h, w = plane.shape
    x0, x1, fx = taps(nw, w)
    y0, y1, fy = taps(nh, h)
    r0, r1 = plane[y0], plane[y1]
    top = r0[:, x0] + (r0[:, x1] - r0[:, x0]) * fx
    bottom = r1[:, x0] + (r1[:, x1] - r1[:, x0]) * fx
    return (top + (bottom - top) * fy[:, None]).astype(np.float32)


def outputs_to_depth(log_depth, log_scale, s, h, w, downsample, tau):
    """The output side of Rust `OnnxFusion::fuse`: crop the padding, resize back, depth
    D = s exp(log_depth), confidence 1 - exp(-tau / b)."""
    rh, rw = -(-h // downsample), -(-w // downsample)
    ld = resize_bilinear(np.asarray(log_depth).reshape(log_depth.shape[-2:])[:rh, :rw], h, w)
    lb = resize_bilinear(np.asarray(log_scale).reshape(log_scale.shape[-2:])[:rh, :rw], h, w)
    depth = np.float32(s) * np.exp(np.clip(ld, -30, 30))
    conf = 1.0 - np.exp(-np.float32(tau) / np.exp(np.clip(lb, -30, 30)))
    return depth.astype(np.float32), conf.astype(np.float32)


def reduce_gt(gt, f):
    """Ground truth at network resolution: the mean of the block's valid (> 0) depths, 0
    where it has none."""
    return reduce(gt, (gt > 0).astype(np.float32), f)[0]


def read_npy_slots(path, h, w):
    """slots.npy of an export (4*2*H x W) -> 4 x 2 x H x W."""
    return np.load(path).reshape(SLOTS, 2, h, w)
