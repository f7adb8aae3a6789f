"""The interface between phases is the checkpoint format, not a shared class: every script's
policy (written out in each script) has the same state_dict keys and shapes, loads every other
script's policy checkpoint, and gives the same actions and log-probabilities."""

import importlib
import sys

import pytest
import torch

from conftest import ROOT

sys.path.insert(0, str(ROOT / "baselines"))
SCRIPTS = ["sac_ml", "align", "aca_online", "make_dataset", "sac", "cql", "balanced_replay"]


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
    ref_sample = ref.sample(noise, with_u=True)
    for dst in SCRIPTS:
        other = _actor_cls(dst).from_state(blob["actor_config"], blob["actor"], "cpu")
        assert [(k, v.shape) for k, v in other.state_dict().items()] == [(k, v.shape) for k, v in made.state_dict().items()]
        d = other.dist(s)
        assert torch.equal(d.log_prob(a), ref.log_prob(a)), (src, dst)
        for x, y in zip(d.sample(noise, with_u=True), ref_sample):
            assert torch.equal(x, y), (src, dst)
        assert torch.equal(other.act(s), made.act(s))


PLUMBING = sorted((ROOT / "aca_common").glob("*.py"))
SCRIPT_FILES = [ROOT / f"{s}.py" for s in ("sac_ml", "align", "aca_online", "make_dataset")] + sorted(
    (ROOT / "baselines").glob("*.py"))


def test_plumbing_defines_no_network_and_no_loss():
    """aca_common defines no network and computes no loss (no torch.nn.functional losses). Its one
    nn.Module subclass, the container `Nets` that holds a script's networks by name, makes no layer,
    no parameter and no tensor operation of its own."""
    import ast
    for f in PLUMBING:
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                bases = [ast.unparse(b) for b in node.bases]
                if any(b.endswith("Module") for b in bases):
                    assert (f.name, node.name) == ("optim.py", "Nets"), f"{f.name}: class {node.name}({bases})"
                    used = {ast.unparse(n) for n in ast.walk(node) if isinstance(n, ast.Attribute)}
                    assert not {u for u in used if u.startswith(("nn.", "torch.", "F."))} - {"nn.Module"}, used
            if isinstance(node, ast.Attribute):
                assert not node.attr.endswith("_loss") or node.attr == "log_loss", f"{f.name}: {ast.unparse(node)}"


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
