"""``difftex validate FILE``: check any difftex YAML file by its version key.

Pipelines and captures are checked here; other kinds (scenes, suites) by the validator that
their package registers in the ``difftex.validators`` entry-point group under the version key
(``difftex_scene``), so the framework need not import the simulator.
"""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

from .errors import YamlError
from .yamlio import load_yaml

VALIDATORS_GROUP = "difftex.validators"
KINDS = {
    "difftex_pipeline": "pipeline",
    "difftex_capture": "capture",
    "difftex_scene": "scene",
    "difftex_suite": "suite",
    "difftex_truth": "ground truth",
}


def validate_file(path: str | Path) -> str:
    """Validate ``path``; returns its kind, raises a DifftexError with file:line otherwise."""
    path = Path(path)
    data = load_yaml(path)
    key = next((k for k in KINDS if isinstance(data, dict) and k in data), None)
    if key is None:
        line, col = getattr(data, "mark", (1, 1))
        raise YamlError(
            "not a difftex file: none of " + ", ".join(KINDS) + " is set",
            path,
            line,
            col,
            fix="start the file with e.g. 'difftex_pipeline: 1'",
        )
    if key == "difftex_pipeline":
        from .pipeline import load_pipeline

        load_pipeline(path)
    elif key == "difftex_capture":
        from .capture import open_capture

        if path.name != "capture.yaml":
            raise YamlError(
                "a capture file must be named capture.yaml",
                path,
                fix="rename it to capture.yaml inside its capture directory",
            )
        open_capture(path.parent)
    elif key == "difftex_truth":
        from .capture import _open_truth

        if path.name != "truth.yaml" or path.parent.name != "ground_truth":
            raise YamlError(
                "a truth file must be ground_truth/truth.yaml",
                path,
                fix="keep it as ground_truth/truth.yaml inside its capture directory",
            )
        _open_truth(path.parent.parent, None)  # alone, its frame count has nothing to match
    else:
        for ep in metadata.entry_points(group=VALIDATORS_GROUP):
            if ep.name == key:
                ep.load()(path)
                break
        else:
            raise YamlError(
                f"no installed validator for {KINDS[key]} files",
                path,
                fix="install the difftex distribution that provides it",
            )
    return KINDS[key]
