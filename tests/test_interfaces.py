"""The interface between phases is the checkpoint format, not a shared class: every script's
policy (written out in each script) has the same state_dict keys and shapes, loads every other
script's policy checkpoint, and gives the same actions and log-probabilities."""

import importlib
import sys

import pytest
import torch

from conftest import ROOT

sys.path[:0] = [str(ROOT / "baselines"), str(ROOT / "agents")]
SCRIPTS = ["sac_ml", "align", "aca_online", "make_dataset", "sac", "cql", "balanced_replay", "train_agent"]


def _actor_cls(name):
    return importlib.import_module(name).Actor


@pytest.mark.parametrize("src", SCRIPTS)
def test_every_actor_reads_every_policy_checkpoint(src):
    torch.manual_seed(0)
    made = _actor_cls(src)(11, 3)
    blob = dict(actor_config=made.config, actor=made.state_dict())
    s = torch.randn(64, 11)
    a = torch.rand(64, 3) * 1.8 - 0.9
    noise = torch.randn(64, 3)
    ref = made.dist(s)
    ref_sample = ref.sample(noise)
    for dst in SCRIPTS:
        other = _actor_cls(dst)(**blob["actor_config"])  # what every phase does with a checkpoint's policy
        other.load_state_dict(blob["actor"])
        assert [(k, v.shape) for k, v in other.state_dict().items()] == [(k, v.shape) for k, v in made.state_dict().items()]
        d = other.dist(s)
        assert torch.equal(d.log_prob(a), ref.log_prob(a)), (src, dst)
        for x, y in zip(d.sample(noise), ref_sample):  # the action and its log-prob
            assert torch.equal(x, y), (src, dst)
        assert torch.equal(other.act(s), made.act(s))


PLUMBING = sorted((ROOT / "aca_common").glob("*.py"))
SCRIPT_FILES = [ROOT / f"{s}.py" for s in ("sac_ml", "align", "aca_online", "make_dataset")] + sorted(
    (ROOT / "baselines").glob("*.py")) + [ROOT / "agents" / "train_agent.py"]


def test_plumbing_defines_no_network_and_no_loss():
    """aca_common defines no network (no nn.Module) and computes no loss (no torch.nn.functional losses)."""
    import ast
    for f in PLUMBING:
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                bases = [ast.unparse(b) for b in node.bases]
                assert not any(b.endswith("Module") for b in bases), f"{f.name}: class {node.name}({bases})"
            if isinstance(node, ast.Attribute):
                assert not node.attr.endswith("_loss") or node.attr == "log_loss", f"{f.name}: {ast.unparse(node)}"


TRAINING_SCRIPTS = [ROOT / f"{s}.py" for s in ("sac_ml", "aca_online")] + [
    ROOT / "baselines" / f"{s}.py" for s in ("sac", "cql", "awac", "balanced_replay")] + [ROOT / "agents" / "train_agent.py"]


def test_every_optimiser_step_is_in_the_update_text():
    """Each training script's `update` shows every optimiser's step as ordinary PyTorch:
    `opts[role].zero_grad()`, a `.backward()`, `opts[role].step()` for every role it makes optimisers for."""
    import ast
    for f in TRAINING_SCRIPTS:
        tree = ast.parse(f.read_text())
        funcs = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}
        update = ast.unparse(funcs["update"])
        assert ".backward()" in update, f.name
        made = next(n for n in ast.walk(tree) if isinstance(n, ast.Assign) and ast.unparse(n.targets[0]) == "opts")
        roles = [k.arg for k in made.value.keywords]
        for role in roles:
            for call in (f"opts['{role}'].zero_grad()", f"opts['{role}'].step()"):
                assert call in update, f"{f.name}: {call}"
        assert "opts.step(" not in f.read_text(), f.name


def test_scripts_import_only_the_plumbing_and_no_private_torch():
    """No script imports another script; no file calls a private torch._* function."""
    import ast
    names = {f.stem for f in SCRIPT_FILES}
    for f in SCRIPT_FILES + PLUMBING:
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                assert not any(m.split(".")[0] in names for m in mods), f"{f.name} imports {mods}"
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                assert ast.unparse(node.value).split(".")[0] != "torch", f"{f.name}: {ast.unparse(node)}"
