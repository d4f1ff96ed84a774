"""The layers of docs/architecture.md, enforced: every import of every module (top-level, inside functions,
and module names given to importlib as strings) points down or sideways within its own package, a stage
imports another stage only through the declared contracts, and imports inside functions are either heavy
third-party packages kept off the CLI start-up path or made by the command-line entry modules."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("snapseg", "rasterize", "pretrain", "localize", "finetune")
STAGES = ("rasterize", "pretrain", "localize", "finetune")

# Lowest first. A module may import its own layer's package and any lower layer.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("infra", ("snapseg", "snapseg.infra")),
    ("geo", ("snapseg.geo",)),
    ("data", ("snapseg.data",)),
    ("model", ("snapseg.model",)),
    ("importers", ("snapseg.importers",)),
    ("exporters", ("snapseg.exporters",)),
    ("synth", ("snapseg.synth",)),
    ("stages", STAGES),
    ("app", ("snapseg.app", "snapseg.__main__")),
]
# importers and synth both write the dataset format, exporters read it; none of the three imports another.
PEERS = {frozenset({"importers", "synth"}), frozenset({"importers", "exporters"}), frozenset({"exporters", "synth"})}
# The only stage-to-stage imports: localization reads a pretraining run's settings through its contract.
STAGE_CONTRACTS = {("localize", "pretrain.config")}
# Imported inside functions so that `snapseg --help` and light commands never pay for them (import times
# measured on the 2-core machine: Lightning 4-13 s, torch 3.8, torchmetrics, open3d 2.1, scikit-learn 2.3,
# matplotlib 1.3, rasterio 1.2, laspy 0.5, pyproj 0.3, OpenCV 0.3, OmegaConf 0.27, tqdm 0.17).
LAZY_THIRD_PARTY = {
    "torch",
    "lightning",
    "torchmetrics",
    "safetensors",  # safetensors.torch imports torch
    "open3d",
    "pycolmap",
    "rasterio",
    "affine",
    "laspy",
    "pyproj",
    "matplotlib",
    "sklearn",
    "dask",
    "distributed",
    "cv2",
    "omegaconf",
    "tqdm",
    "selenium",  # the report page check in the tests only
}


# First-party imports kept inside a function, each with its reason.
LAZY_FIRST_PARTY = {
    # Tile stays numpy-only: the rasterizer's worker processes never import torch (1 s and 230 MB each).
    ("snapseg.geo.tiles", "snapseg.geo.geometry"),
    # The output contracts are read by `snapseg demo --help` and the API's import; the dataset reader imports
    # torch (through the cameras).
    ("snapseg.data.outputs", "snapseg.data.dataset"),
    # `snapseg import --help` builds the orthophoto importer's flags; its raster code imports rasterio and pyproj.
    ("snapseg.importers.orthophoto", "snapseg.importers.georaster"),
}


def is_entry(module: str) -> bool:
    """Command-line entry modules: imported by `snapseg --help`, so they import their stage in `run`."""
    last = module.rsplit(".", 1)[-1]
    return (
        module in ("snapseg.app.cli", "snapseg.app.api", "snapseg.app.demo") or last == "cli" or last.endswith("_cli")
    )


def layer_of(module: str) -> int:
    best, rank = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), i
    return rank


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(source: str, module: str, is_package: bool) -> list[tuple[str, int, bool, bool]]:
    """(imported name, line, inside a function, given as a string) for each import of ``source`` and each
    string constant that may name a module for importlib."""
    package = module if is_package else module.rpartition(".")[0]
    out: list[tuple[str, int, bool, bool]] = []

    def visit(node: ast.AST, nested: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = nested or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                out.extend((a.name, child.lineno, inner, False) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                target = child.module or ""
                if child.level:
                    base = package.split(".")[: len(package.split(".")) - child.level + 1]
                    target = ".".join(base + ([child.module] if child.module else []))
                out.extend((f"{target}.{a.name}", child.lineno, inner, False) for a in child.names)
                out.append((target, child.lineno, inner, False))
            elif isinstance(child, ast.Constant) and isinstance(child.value, str):
                out.append((child.value, child.lineno, inner, True))
            visit(child, inner)

    visit(ast.parse(source), False)
    return out


def first_party(name: str, known: set[str]) -> str | None:
    """The first-party module ``name`` refers to (a module, or a name inside one), else None."""
    while name:
        if name in known:
            return name
        name = name.rpartition(".")[0]
    return None


def violations(sources: dict[str, tuple[str, bool]]) -> list[str]:
    """Each broken rule as ``module:line: message``; ``sources`` maps module -> (source, is_package)."""
    known = set(sources)
    found: dict[tuple[str, int, str], str] = {}  # one message per rule and line: the most specific name
    for module, (source, is_package) in sorted(sources.items()):
        here = layer_of(module)
        for name, line, nested, as_string in imports_of(source, module, is_package):
            target = (name if name in known else None) if as_string else first_party(name, known)
            if target is None:
                top = name.split(".")[0]
                if nested and not as_string and top not in LAZY_THIRD_PARTY and top not in PACKAGES:
                    found.setdefault(
                        (module, line, "lazy"),
                        f"{module}:{line}: imports {name} inside a function (not a documented lazy import)",
                    )
                continue
            if target in (module, "snapseg"):
                continue
            there = layer_of(target)
            kind_here, kind_there = LAYERS[here][0], LAYERS[there][0]
            if there > here:
                found.setdefault(
                    (module, line, "up"),
                    f"{module}:{line}: {kind_here} imports {target} of the higher layer {kind_there}",
                )
            elif frozenset({kind_here, kind_there}) in PEERS:
                found.setdefault((module, line, "peer"), f"{module}:{line}: {kind_here} imports its peer {target}")
            elif kind_here == kind_there == "stages":
                stage, other = module.split(".")[0], target.split(".")[0]
                if stage != other and (stage, target) not in STAGE_CONTRACTS:
                    found.setdefault(
                        (module, line, "stage"),
                        f"{module}:{line}: stage {stage} imports {target} (not a declared contract)",
                    )
            if nested and not as_string and not is_entry(module) and (module, target) not in LAZY_FIRST_PARTY:
                found.setdefault(
                    (module, line, "hoist"),
                    f"{module}:{line}: imports {target} inside a function (hoist it to the top)",
                )
    return list(found.values())


def project_sources(root: Path) -> dict[str, tuple[str, bool]]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            out[module_name(path, root)] = (path.read_text(), path.name == "__init__.py")
    return out


def test_every_module_has_a_layer():
    unplaced = [m for m in project_sources(ROOT) if layer_of(m) < 0]
    assert unplaced == []


def test_imports_follow_the_layers():
    assert violations(project_sources(ROOT)) == []


def test_a_planted_upward_import_fails():
    sources = project_sources(ROOT)
    before = set(violations(sources))
    geometry, is_package = sources["snapseg.geo.geometry"]
    sources["snapseg.geo.geometry"] = (geometry + "\nfrom snapseg.app import demo\n", is_package)
    planted = [v for v in violations(sources) if v not in before]
    assert len(planted) == 1 and "snapseg.geo.geometry" in planted[0] and "higher layer app" in planted[0]


def test_a_stage_importing_another_stage_fails():
    sources = {
        "finetune.features": ("from pretrain.objective import PoseObjective\n", False),
        "pretrain.objective": ("x = 1\n", False),
        "localize.run": ("from pretrain.config import PretrainConfig\n", False),
        "pretrain.config": ("x = 1\n", False),
    }
    assert violations(sources) == [
        "finetune.features:1: stage finetune imports pretrain.objective (not a declared contract)"
    ]


def test_in_function_imports_are_lazy_heavy_packages_or_entry_modules():
    sources = {
        "snapseg.geo.tiles": ("def f():\n    import torch\n    import json\n", False),
        "snapseg.infra.errors": ("x = 1\n", False),
        "snapseg.data.dataset": ("def g():\n    from snapseg.infra.errors import InputError\n", False),
        "localize.cli": ("def run():\n    from snapseg.infra.errors import InputError\n", False),
    }
    assert violations(sources) == [
        "snapseg.data.dataset:2: imports snapseg.infra.errors inside a function (hoist it to the top)",
        "snapseg.geo.tiles:3: imports json inside a function (not a documented lazy import)",
    ]
