"""provenance: what made a trained state beyond its settings, and a digest of it."""
import torch

from torchrl_hdt.train.provenance import (describe_runs, environment, models_digest, package_versions, stage_provenance,
                                          state_digest)
from torchrl_hdt.train.stage import GeneratorState, Stage


def _trained(directory, iterations=4, lr=0.1):
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 1)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    gen = GeneratorState(torch.Generator().manual_seed(0))

    def step(_):
        loss = net(torch.randn(8, 3, generator=gen.generator)).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return {"loss": loss.item()}

    state = {"net": net, "opt": opt, "gen": gen}
    return state, Stage("fit", directory, iterations, 2, progress=False).run(state, step)


def test_the_digest_is_the_same_trained_here_or_read_back_and_changes_with_one_bit(tmp_path):
    state, done = _trained(tmp_path / "a")
    assert done["digest"] == state_digest(state)
    _, again = _trained(tmp_path / "a")  # read back from the finished checkpoint, into fresh objects
    assert again["resumed_from"] == 4 and again["digest"] == done["digest"]
    _, other = _trained(tmp_path / "b", lr=0.1 + 1e-9)  # another run of other settings
    assert other["digest"] != done["digest"]
    with torch.no_grad():
        state["net"].weight.view(-1)[0] = torch.nextafter(state["net"].weight.view(-1)[0], torch.tensor(1.0))
    assert state_digest(state) != done["digest"]


def test_the_environment_names_threads_cpu_kernels_and_versions():
    here = environment()
    assert here["threads"] == torch.get_num_threads()
    assert here["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert here["versions"]["torch"] == package_versions()["torch"] == torch.__version__
    assert "auto precision" in here["cpu"]


def test_a_stage_records_each_stretch_of_training_and_a_model_digest_needs_every_stage(tmp_path):
    _, done = _trained(tmp_path)
    assert [r["iterations"] for r in done["runs"]] == [[0, 4]]
    assert done["runs"][0]["threads"] == torch.get_num_threads()
    kept = stage_provenance(done)
    assert kept == {"digest": done["digest"], "runs": done["runs"]}
    one = models_digest({"pretrain-a/pretrain": kept})
    assert len(one) == 12 and one != models_digest({"pretrain-a/pretrain": kept, "hypernet-b/hypernet": kept})
    assert models_digest({"pretrain-a/pretrain": kept, "hypernet-b/hypernet": {"digest": None}}) == ""
    assert describe_runs(done["runs"]).startswith(f"{torch.get_num_threads()} thread")
