"""Which samples of a training export are validation: never trained on, used to choose
between runs (training/compare_validation.py) and to monitor training; not the held-out
test frames, which no export for training contains (7-Scenes 200-299, ICL-NUIM 150-210).
The real validation targets lie inside their sequence's training range, so that each has
sources on both sides as most targets of a video have; the targets within MARGIN frames of
them (nearly the same views) are left out of training too. Plain Python, so both the Debian
interpreter (training) and .venv (evaluation) import it."""

# (first, last + 1) of the validation targets; the same ranges as `bench fusion --split validation`.
VALIDATION = {"seven_scenes": (110, 130), "icl_nuim": (95, 115)}
MARGIN = 10
VAL_SYNTHETIC_EVERY = 20


def describe():
    """The split in words, for the provenance and the model card."""
    real = ", ".join(f"{name} targets {a}-{b - 1} (training leaves out {a - MARGIN}-{b - 1 + MARGIN})" for name, (a, b) in VALIDATION.items())
    return f"{real}, every {VAL_SYNTHETIC_EVERY}th synthetic"


def role(entry):
    """"validation", "train" or "left_out" (the margin) for a sample of an export's index.json."""
    number = int(entry["id"].rsplit("_", 1)[1])
    if entry["source"] in VALIDATION:
        a, b = VALIDATION[entry["source"]]
        if a <= number < b:
            return "validation"
        return "left_out" if a - MARGIN <= number < b + MARGIN else "train"
    return "validation" if number % VAL_SYNTHETIC_EVERY == VAL_SYNTHETIC_EVERY - 1 else "train"


def is_validation(entry):
    return role(entry) == "validation"
