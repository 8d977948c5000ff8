"""The one-way flow of imports, checked on the source (no import needed)."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def imported_modules(path: pathlib.Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_configs_do_not_import_the_evaluator():
    for path in sorted((ROOT / "configs").glob("*.py")):
        bad = {m for m in imported_modules(path)
               if m.startswith(("posa_jax.evaluate", "posa_jax.task_eval", "experiments"))}
        assert not bad, f"{path.name} imports {sorted(bad)}"


def test_the_config_schema_names_the_sim_conditions():
    from posa_jax import config
    from posa_jax.sim import scene
    assert config.CONDITIONS == scene.CONDITIONS
    assert config.eval_defaults().conditions == ",".join(scene.CONDITIONS)


ABOVE_DATA = ("posa_jax.models", "posa_jax.policies", "posa_jax.training", "posa_jax.train",
              "posa_jax.evaluate", "posa_jax.task_eval", "posa_jax.recovery",
              "posa_jax.quickstart", "experiments", "notes")


def test_the_sim_and_the_data_import_nothing_above_them():
    """sim -> data -> model/training -> evaluation -> experiments: posa_jax.sim imports no
    posa_jax.data, and neither imports the model, the training or the evaluation."""
    for layer, banned in (("sim", ABOVE_DATA + ("posa_jax.data",)), ("data", ABOVE_DATA)):
        for path in sorted((ROOT / "posa_jax" / layer).glob("*.py")):
            bad = {m for m in imported_modules(path) if m.startswith(banned)}
            assert not bad, f"posa_jax/{layer}/{path.name} imports {sorted(bad)}"
