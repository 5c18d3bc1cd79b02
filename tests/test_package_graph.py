"""The packages of ``grip_lightning`` import one way only: each may import the packages of the
layers below it (later in ``LAYERS``), never those above, so there are no circles and a
package can be read, tested and shipped without what sits on top of it.

Every module's imports are read with ``ast``, those inside functions (the lazy ones) and
under ``if TYPE_CHECKING:`` included; a new upward import fails here with its file, line
and statement. To place a new package, add it to ``LAYERS``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import grip_lightning

#: top to bottom: a package may import the packages of any later layer
LAYERS: list[tuple[str, ...]] = [
    ("cli",),  # the grip command
    ("experiments",),  # many runs: seeds and folds, sweeps, ablations, compare, bench
    ("train",),  # GripModule, LightningCLI
    ("eval",),  # the official rule, submission files, evaluate, figures
    ("deploy",),  # Predictor, export; no Lightning
    ("models", "data", "prep"),  # nets; the contract and batches; raw formats -> contract
    ("util", "pretrained"),  # atomic writes, errors, devices, processes; released weights
]
#: imports allowed inside one layer (importer, imported): prep writes the contract data reads;
#: a net's graph settings default to the data's (``GraphConfig``)
SIDEWAYS = {("prep", "data"), ("models", "data")}

ROOT = Path(grip_lightning.__file__).parent
LAYER_OF = {pkg: i for i, layer in enumerate(LAYERS) for pkg in layer}


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, dotted module) of every import in ``source``, at any depth; relative imports
    resolved against ``module``; ``from a import b`` gives ``a.b`` (b may be a module)."""
    found: list[tuple[int, str]] = []
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            found += [(node.lineno, f"{base}.{a.name}") for a in node.names]
    return found


def _package(dotted: str) -> str | None:
    """The ``grip_lightning`` subpackage of a dotted name (None: outside, or the root)."""
    parts = dotted.split(".")
    if parts[0] != "grip_lightning" or len(parts) < 2:
        return None
    return parts[1] if (ROOT / parts[1]).is_dir() else None


def allowed(importer: str, imported: str) -> bool:
    if importer == imported:
        return True
    if LAYER_OF[importer] == LAYER_OF[imported]:
        return (importer, imported) in SIDEWAYS
    return LAYER_OF[imported] > LAYER_OF[importer]


def wrong_way_imports(root: Path = ROOT) -> list[str]:
    """``file:line: statement (pkg -> pkg)`` for each import against ``LAYERS``."""
    bad = []
    for path in sorted(root.rglob("*.py")):
        module = _module_name(path, root)
        own = _package(module)
        if own is None:
            continue  # grip_lightning/__init__.py: imports nothing of its own
        source = path.read_text()
        lines = source.splitlines()
        rel = path.relative_to(root.parent.parent)  # src/grip_lightning/...
        wrong = {(line, target) for line, dotted in
                 imported_modules(source, module, path.name == "__init__.py")
                 if (target := _package(dotted)) is not None and not allowed(own, target)}
        bad += [f"{rel}:{line}: {lines[line - 1].strip()}  ({own} -> {target})"
                for line, target in sorted(wrong)]
    return bad


def test_every_package_has_a_layer() -> None:
    packages = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
    assert packages == set(LAYER_OF), (
        f"place these in LAYERS: {sorted(packages - set(LAYER_OF))}; "
        f"gone: {sorted(set(LAYER_OF) - packages)}")


def test_packages_import_one_way() -> None:
    bad = wrong_way_imports()
    order = " -> ".join("/".join(layer) for layer in LAYERS)
    assert not bad, (f"imports against the package order {order} "
                     f"(sideways only {sorted(SIDEWAYS)}):\n" + "\n".join(bad))


def test_the_check_sees_lazy_relative_and_type_checking_imports() -> None:
    source = textwrap.dedent("""
        from typing import TYPE_CHECKING
        import grip_lightning.util.atomic
        if TYPE_CHECKING:
            from grip_lightning.train.module import GripModule
        def f():
            from grip_lightning import experiments
            from ..cli import main
            from . import contract
    """)
    got = imported_modules(source, "grip_lightning.data.online", is_package=False)
    assert sorted(got) == [
        (2, "typing.TYPE_CHECKING"), (3, "grip_lightning.util.atomic"),
        (5, "grip_lightning.train.module.GripModule"), (7, "grip_lightning.experiments"),
        (8, "grip_lightning.cli.main"), (9, "grip_lightning.data.contract")]
    targets = [_package(d) for _, d in sorted(got)]
    assert [t for t in targets if t and not allowed("data", t)] == ["train", "experiments", "cli"]
    assert allowed("prep", "data") and not allowed("data", "prep")
    assert allowed("models", "data") and not allowed("data", "models")
    assert allowed("eval", "deploy") and not allowed("deploy", "eval")


def test_deploy_imports_no_lightning() -> None:
    """``grip_lightning.deploy`` (the Predictor, checkpoint loading, export) imports no
    Lightning: a checkpoint's net is rebuilt by ``models.registry``."""
    modules = sorted(f"grip_lightning.deploy.{p.stem}" for p in (ROOT / "deploy").glob("*.py")
                     if p.stem != "__init__")
    code = (f"import sys, grip_lightning.deploy, {', '.join(modules)}; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('lightning', 'pytorch_lightning')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]", out
