"""The house's plan, checked: layers import only downwards, no module imports itself
back, and runs trained before a refactor still resume after it."""

import ast
import os
import shutil
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "fixtures"))

import make_checkpoint_v1 as v1  # noqa: E402

PACKAGE = os.path.join(os.path.dirname(HERE), "cheaper_nerf_tf")
# a module may import its own package and packages of lower layers, never a higher one:
# the fields (and their contract) know nothing of rendering; the render math nothing of
# data on disk, methods, training or commands; a method (methods/) builds from them and
# the training asks it
LAYERS = {"errors": 0, "config": 0, "config_fields": 0, "config_sections": 0, "progress": 0, "native": 0, "fields": 1, "rendering": 2,
          "data": 3, "evaluation": 4, "export": 5, "capture": 5, "methods": 6, "training": 7,
          "viewer": 8, "cli": 9}


def package_imports():
    """{module: {imported cheaper_nerf_tf modules}} for every module of the package,
    imports inside functions included (a lazy import is still a dependency)."""
    graph = {}
    for folder, _, files in os.walk(PACKAGE):
        for name in files:
            if not name.endswith(".py"):
                continue
            path = os.path.join(folder, name)
            rel = os.path.relpath(path, os.path.dirname(PACKAGE))[:-3].replace(os.sep, ".")
            module = rel[:-len(".__init__")] if rel.endswith(".__init__") else rel
            deps = set()
            for node in ast.walk(ast.parse(open(path).read())):
                if isinstance(node, ast.ImportFrom) and node.module and \
                        node.module.startswith("cheaper_nerf_tf"):
                    for alias in node.names:  # `from pkg import module` names a module
                        sub = f"{node.module}.{alias.name}"
                        is_module = os.path.exists(os.path.join(
                            os.path.dirname(PACKAGE), *sub.split(".")) + ".py") or \
                            os.path.isdir(os.path.join(os.path.dirname(PACKAGE), *sub.split(".")))
                        deps.add(sub if is_module else node.module)
                elif isinstance(node, ast.Import):
                    deps |= {a.name for a in node.names if a.name.startswith("cheaper_nerf_tf")}
            graph[module] = deps - {module}
    return graph


def layer_of(module: str) -> int:
    parts = module.split(".")
    return LAYERS[parts[1]] if len(parts) > 1 else -1


def test_every_package_module_has_a_layer():
    unplaced = sorted(m for m in package_imports() if m.count(".") and
                      m.split(".")[1] not in LAYERS)
    assert not unplaced, f"modules outside the layer map of tests/test_layout.py: {unplaced}"


def test_no_module_imports_a_higher_layer():
    wrong = []
    for module, deps in package_imports().items():
        for dep in deps:
            if dep == "cheaper_nerf_tf":
                continue
            same_package = dep.split(".")[1] == module.split(".")[1] if module.count(".") else False
            lower = layer_of(dep) < layer_of(module) or layer_of(dep) == layer_of(module) == 0
            if not same_package and not lower:
                wrong.append(f"{module} -> {dep}")
    assert not wrong, "imports against the layers: " + ", ".join(sorted(wrong))


def test_the_import_graph_has_no_cycle():
    graph = package_imports()

    def resolve(dep):  # `from cheaper_nerf_tf.data import Scene` depends on data/__init__
        return dep if dep in graph else None

    state, cycles = {}, []

    def visit(node, path):
        state[node] = "open"
        for dep in sorted(filter(None, map(resolve, graph[node]))):
            if state.get(dep) == "open":
                cycles.append(" -> ".join(path[path.index(dep):] + [dep]))
            elif dep not in state:
                visit(dep, path + [dep])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, f"import cycles: {cycles}"


def fixture_run(tmp_path):
    """(the Config of a copy of checkpoint_v1's run, to step 6; its expected outputs)."""
    from cheaper_nerf_tf.config import Config
    from cheaper_nerf_tf.data import procedural

    scene = str(tmp_path / "scene")
    procedural.write_scene(scene, size=16, n_train=6, n_val=2, n_test=2)
    run = str(tmp_path / "run")
    shutil.copytree(v1.OUT, run)
    s = {k: dict(v) for k, v in v1.SETTINGS.items()}
    s["data"]["data_dir"] = scene
    s["train"].update(run_dir=run, max_steps=6)
    return Config().replace(**s), np.load(os.path.join(v1.OUT, "expected.npz"))


def test_a_run_trained_before_the_package_move_resumes(tmp_path):
    """tests/fixtures/checkpoint_v1 was written by the code before the package layout
    moved (commit 80ba4e7): today's code restores every variable, renders the same
    colours and keeps training it."""
    from cheaper_nerf_tf.training.trainer import Trainer

    cfg, expected = fixture_run(tmp_path)
    trainer = Trainer(cfg, log=lambda m: None)
    assert trainer.restore() == int(expected["step"]) == 4
    out = trainer.make_chunk_renderer()(*v1.probe_rays())
    np.testing.assert_allclose(out.rgb.numpy(), expected["rgb"], atol=1e-5)
    np.testing.assert_allclose(out.acc.numpy(), expected["acc"], atol=1e-5)
    np.testing.assert_array_equal(trainer.grid.occupied.numpy(), expected["occupied"])
    stats = trainer.train()
    assert stats["steps_run"] == 2 and trainer.step_value == 6


def test_load_run_restores_the_fields_of_old_and_new_checkpoints_without_an_optimizer(
        tmp_path, monkeypatch):
    """Keras 3 layers do not expose their variables to tf.train.Checkpoint: a checkpoint
    from before the `weights` entry holds them only through the optimizer, and load_run
    (which has none) must still restore them; a new one restores them directly."""
    from cheaper_nerf_tf.training import checkpoints
    from cheaper_nerf_tf.training.run import Run, load_run
    from cheaper_nerf_tf.training.trainer import Trainer

    cfg, expected = fixture_run(tmp_path)
    old = load_run(cfg, log=lambda m: None)
    assert not hasattr(old, "optimizer")
    out = old.make_chunk_renderer()(*v1.probe_rays())
    np.testing.assert_allclose(out.rgb.numpy(), expected["rgb"], atol=1e-5)
    trainer = Trainer(cfg, log=lambda m: None)
    trainer.train()  # writes ckpt-6 in today's layout
    assert checkpoints.has_entry(trainer.checkpoints.latest, checkpoints.WEIGHTS)
    monkeypatch.setattr(Run, "_legacy_checkpoint", lambda self: 1 / 0)
    new = load_run(cfg, log=lambda m: None)
    assert new.step_value == 6
    for a, b in zip(trainer.trainable_variables, new.trainable_variables):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
