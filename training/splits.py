"""Which samples of a training export are validation: never trained on, used to choose
between runs (training/compare_validation.py) and to monitor training; not the held-out
test frames, which no export for training contains (7-Scenes 200-299, ICL-NUIM 150-210).
Plain Python, so both the Debian interpreter (training) and .venv (evaluation) import it."""

VAL_SEVEN_SCENES_FROM = 180
VAL_ICL_FROM = 130
VAL_SYNTHETIC_EVERY = 20


def is_validation(entry):
    """`entry`: a sample of an export's index.json."""
    number = int(entry["id"].rsplit("_", 1)[1])
    if entry["source"] == "seven_scenes":
        return number >= VAL_SEVEN_SCENES_FROM
    if entry["source"] == "icl_nuim":
        return number >= VAL_ICL_FROM
    return number % VAL_SYNTHETIC_EVERY == VAL_SYNTHETIC_EVERY - 1
