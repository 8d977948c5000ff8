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
    posa_jax.data, and neither imports the model, the training or the evaluation; the models
    import neither the world nor the data."""
    for layer, banned in (("sim", ABOVE_DATA + ("posa_jax.data",)), ("data", ABOVE_DATA),
                          ("models", ("posa_jax.sim", "posa_jax.data", "posa_jax.evaluate",
                                      "posa_jax.train", "experiments"))):
        for path in sorted((ROOT / "posa_jax" / layer).glob("*.py")):
            bad = {m for m in imported_modules(path) if m.startswith(banned)}
            assert not bad, f"posa_jax/{layer}/{path.name} imports {sorted(bad)}"


def module_graph() -> dict[str, set[str]]:
    """posa_jax module -> the posa_jax modules it imports anywhere in its source (the imports
    inside functions too: a lazy import is still an arrow)."""
    paths = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
             for p in (ROOT / "posa_jax").rglob("*.py")}
    graph = {}
    for mod, path in paths.items():
        deps = set()
        for name in imported_modules(path):
            while name and name not in paths:   # posa_jax.sim.scene.sample -> posa_jax.sim.scene
                name = name.rpartition(".")[0]
            if name and name != mod and name != "posa_jax":
                deps.add(name)
        graph[mod] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import cycle as [a, b, ..., a], or [] if the graph is acyclic (depth-first)."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == "open":
                return stack[stack.index(dep):] + [dep]
            if dep not in state and (cycle := visit(dep)):
                return cycle
        state[node] = "done"
        stack.pop()
        return []

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return []


def test_the_package_has_no_import_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    graph = module_graph()
    assert "posa_jax.sim.scene" in graph["posa_jax.evaluate"]
    cycle = find_cycle(graph)
    assert not cycle, " -> ".join(cycle)


def test_experiments_are_modules_that_import_only_the_package():
    """Each script in experiments/ runs as ``python -m experiments.<name>`` (its docstring says
    so and names what it makes), edits no import path and imports no other script."""
    for path in sorted((ROOT / "experiments").glob("*.py")):
        text = path.read_text()
        assert "sys.path" not in text, f"experiments/{path.name} edits sys.path"
        doc = ast.get_docstring(ast.parse(text)) or ""
        assert f"python -m experiments.{path.stem}" in doc, \
            f"experiments/{path.name}: its docstring gives no `python -m experiments.{path.stem}`"
        bad = {m for m in imported_modules(path) if m.startswith(("experiments", "tests", "notes"))}
        assert not bad, f"experiments/{path.name} imports {sorted(bad)}"
