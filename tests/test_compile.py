"""torch.compile of predict_action_chunk (what `lerobot-rollout --use_torch_compile=true` does)."""

from __future__ import annotations

import torch

from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

from conftest import ACTION_DIM, IMAGE_SHAPE, STATE_DIM, TINY_MODEL


def counting_backend(graphs: list):
    def backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    return backend


def frame(seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.randn(1, STATE_DIM, generator=g),
        "observation.images.top": torch.rand(1, *IMAGE_SHAPE, generator=g),
        "task": ["reach"],
    }


def test_compiled_chunk_is_one_graph_with_eager_actions(features):
    torch._dynamo.reset()
    torch.manual_seed(0)
    policy = OneStepFlowPolicy(OneStepFlowConfig(**features, **TINY_MODEL)).eval()
    with torch.no_grad():
        policy.ema_model.ditx.head.weight.normal_(0, 0.1)
    noise = torch.randn(1, policy.config.horizon, ACTION_DIM)
    eager = policy.predict_action_chunk(frame(0), noise=noise)
    graphs: list = []
    compiled = torch.compile(policy.predict_action_chunk, backend=counting_backend(graphs), fullgraph=True)
    assert torch.equal(compiled(frame(0), noise=noise), eager)
    assert len(graphs) == 1


def test_select_action_under_compile_matches_eager(features):
    torch._dynamo.reset()
    torch.manual_seed(0)
    cfg = OneStepFlowConfig(**features, **TINY_MODEL, n_action_steps=2)
    eager = OneStepFlowPolicy(cfg).eval()
    with torch.no_grad():
        eager.ema_model.ditx.head.weight.normal_(0, 0.1)
    compiled = OneStepFlowPolicy(cfg).eval()
    compiled.load_state_dict(eager.state_dict())
    graphs: list = []
    # exactly what lerobot-rollout installs
    compiled.predict_action_chunk = torch.compile(
        compiled.predict_action_chunk, backend=counting_backend(graphs), fullgraph=True
    )
    noise = torch.randn(1, cfg.horizon, ACTION_DIM)
    for step in range(6):  # three chunks
        a = eager.select_action(frame(step), noise=noise)
        b = compiled.select_action(frame(step), noise=noise)
        assert torch.equal(a, b)
    assert len(graphs) == 1  # compiled once, reused for every chunk
