"""``difftex simulate SCENE.yaml --out DIR [--set key=value ...]`` (entry point difftex.commands).

Renders go through the cache (:mod:`.cache`), then the capture is copied to ``--out`` through a
temporary sibling folder and a rename. Bad input raises :class:`difftex.errors.DifftexError`
subclasses; the difftex CLI turns them into one line and exit code 2.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

from difftex.console import note, quiet
from difftex.errors import OutputError, YamlError
from difftex.imageio import dir_mode

from .cache import cache_root, cached_capture, capture_key
from .scene import builtin_scene_path, load_scene


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="render a simulated capture (frames + ground truth) from a scene file",
        description="Render a scene file (docs/simulator.md) into a capture directory with "
        "ground truth. Renders are cached by content digest.",
    )
    p.add_argument("scene", help="scene YAML file, or the name of a scene in scenes/")
    p.add_argument("--out", required=True, help="capture directory to write (new or empty)")
    p.add_argument(
        "--set",
        dest="sim_overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene value, e.g. camera.width=320",
    )
    p.add_argument(
        "--no-cache",
        dest="sim_no_cache",
        action="store_true",
        help="render afresh and do not store the result in the cache",
    )
    p.add_argument(
        "--cache-dir",
        dest="sim_cache_dir",
        default=None,
        help="cache folder (default $DIFFTEX_CACHE_DIR or ~/.cache/difftex)",
    )
    p.add_argument(
        "--force",
        dest="sim_force",
        action="store_true",
        help="replace an existing capture in --out",
    )
    p.set_defaults(func=run)


def resolve_scene_path(text: str) -> Path:
    path = Path(text)
    if path.is_file():
        return path
    if path.suffix == "" and os.sep not in text:
        return builtin_scene_path(text)
    raise YamlError("scene file not found", text, fix="pass a scene .yaml file or a scene name")


def _progress():
    """Per-frame progress: a bar on a terminal, lines otherwise, none under -q."""
    if quiet():
        return None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = {}

        def update(i, n, name):
            if "bar" not in bar:
                bar["bar"] = tqdm(total=n, desc="simulate", unit="frame", file=sys.stderr)
            bar["bar"].update(1)
            if i == n:
                bar["bar"].close()

        return update

    def log(i, n, name):
        print(f"simulate: frame {i}/{n} {name}", file=sys.stderr, flush=True)

    return log


def _check_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise OutputError("--out exists and is not a directory", out, fix="choose another --out")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise OutputError(
                "--out is not empty",
                out,
                fix="choose a new directory or pass --force to replace a capture",
            )
        if not (out / "capture.yaml").is_file():
            raise OutputError(
                "--out is not empty and holds no capture; refusing to replace it",
                out,
                fix="choose a new directory",
            )


def _publish(source: Path, out: Path) -> None:
    """Copy ``source`` to ``out`` via a temporary sibling and a rename."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        # copyfile, not copy2: files and folders get the umask's modes, not the cache's
        shutil.copytree(source, tmp, dirs_exist_ok=True, copy_function=shutil.copyfile)
        for folder in [tmp, *(p for p in tmp.rglob("*") if p.is_dir() and not p.is_symlink())]:
            os.chmod(folder, dir_mode())
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def run(args) -> int:
    scene = load_scene(resolve_scene_path(args.scene), args.sim_overrides)
    out = Path(args.out)
    _check_out(out, args.sim_force)
    progress = _progress()
    if args.sim_no_cache:
        with tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmp:
            from .rig import simulate

            result = simulate(scene, Path(tmp) / "capture", progress)
            _publish(result.directory, out)
        note(
            f"wrote {out} ({result.frames} frames, {result.variant}, "
            f"{result.seconds_per_frame:.2f} s/frame)"
        )
        return 0
    hit = (
        cache_root(args.sim_cache_dir) / "captures" / capture_key(scene) / "capture.yaml"
    ).is_file()
    source = cached_capture(scene, args.sim_cache_dir, progress)
    _publish(source, out)
    note(f"wrote {out}" + (f" (cached render {source})" if hit else ""))
    return 0


def main(argv=None) -> int:
    """Stand-alone use: ``python -m difftex.simulator.cli SCENE --out DIR``."""
    import argparse

    from difftex.errors import DifftexError

    parser = argparse.ArgumentParser(prog="difftex")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["simulate", *(sys.argv[1:] if argv is None else argv)])
    try:
        return args.func(args)
    except DifftexError as exc:
        print(f"difftex: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
