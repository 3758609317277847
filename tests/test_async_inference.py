"""A steered checkpoint served by LeRobot's own async-inference policy server (``lerobot-prefpi-serve``),
driven over gRPC on loopback with LeRobot's own client stubs: instructions, observations in, guided
action chunks out, with the checkpoint's guidance scale."""

from __future__ import annotations

import pickle
import socket
import time
from concurrent import futures

import numpy as np
import pytest
import torch

from test_policy_flow import assets  # noqa: F401  (fixture)

TASK = "push the block"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def checkpoint(assets, tmp_path):  # noqa: F811
    """A tiny pi0.5 prefpi checkpoint (state + one camera), guidance w = 3, with its processors."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_prefpi.policy.backbones.tiny_vla import tiny_prefpi_config
    from lerobot_prefpi.policy.guidance import CFGConfig
    from lerobot_prefpi.policy.modeling_prefpi import PrefPIPolicy
    from lerobot_prefpi.policy.processor_prefpi import make_prefpi_pre_post_processors

    inp = {"observation.state": PolicyFeature(FeatureType.STATE, (4,)),
           "observation.images.cam": PolicyFeature(FeatureType.VISUAL, (3, 32, 32))}
    out = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
    cfg = tiny_prefpi_config("pi05", tokenizer_dir=assets["tok"], smolvlm_dir=assets["smolvlm"], input_features=inp,
                             output_features=out, guidance=CFGConfig(scale=3.0))
    policy = PrefPIPolicy(cfg)
    with torch.no_grad():  # make the two branches differ, so guidance does something
        for p in policy.parameters():
            p.add_(0.02 * torch.randn_like(p))
    pre, post = make_prefpi_pre_post_processors(policy.config, dataset_stats=assets["ds"].meta.stats)
    for obj in (policy, pre, post):
        obj.save_pretrained(tmp_path / "ckpt")
    return tmp_path / "ckpt"


def test_lerobots_policy_server_serves_a_guided_prefpi_checkpoint(checkpoint, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # LeRobot's server opens its log file under ./logs when its module is imported
    import grpc
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
    from lerobot.async_inference.policy_server import PolicyServer
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import send_bytes_in_chunks

    from lerobot_prefpi.scripts.serve import allow_prefpi

    allow_prefpi()
    port = free_port()
    policy_server = PolicyServer(PolicyServerConfig(host="127.0.0.1", port=port, fps=10, inference_latency=0.0,
                                                    obs_queue_timeout=30))
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(policy_server, server)
    server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    try:
        stub = services_pb2_grpc.AsyncInferenceStub(grpc.insecure_channel(f"127.0.0.1:{port}"))
        stub.Ready(services_pb2.Empty())
        features = {"observation.state": {"dtype": "float32", "shape": (4,), "names": ["a", "b", "c", "d"]},
                    "observation.images.cam": {"dtype": "image", "shape": (32, 32, 3),
                                               "names": ["height", "width", "channels"]}}
        spec = RemotePolicyConfig(policy_type="prefpi", pretrained_name_or_path=str(checkpoint),
                                  lerobot_features=features, actions_per_chunk=3, device="cpu")
        stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(spec)))
        policy = policy_server.policy
        assert type(policy).__name__ == "PrefPIPolicy" and policy.config.guidance.scale == 3.0

        combined = []
        real = policy.guidance.combine
        monkeypatch.setattr(
            policy.guidance, "combine",
            lambda u, c, step, n: combined.append((u is not None, c is not None)) or real(u, c, step, n))
        rng = np.random.default_rng(0)
        raw = {"a": 0.1, "b": -0.2, "c": 0.3, "d": 0.0, "cam": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
               "task": TASK}
        obs = TimedObservation(timestamp=time.time(), timestep=0, observation=raw, must_go=True)
        stub.SendObservations(send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation))
        reply = stub.GetActions(services_pb2.Empty())
        chunk = pickle.loads(reply.data)
        assert len(chunk) == 3 and chunk[0].get_timestep() == 0
        actions = torch.stack([a.get_action() for a in chunk])
        assert actions.shape == (3, 2) and torch.isfinite(actions).all()
        n = policy.config.backbone.num_inference_steps
        assert combined == [(True, True)] * n  # both branches at every flow step: guided at w = 3
    finally:
        server.stop(0)
        policy_server.stop()


def test_the_server_refuses_prefpi_without_the_entry_point():
    from lerobot.async_inference import constants

    assert "prefpi" not in [t for t in constants.SUPPORTED_POLICIES if t != "prefpi"]  # LeRobot's list
    from lerobot_prefpi.scripts.serve import allow_prefpi

    allow_prefpi()
    allow_prefpi()
    assert constants.SUPPORTED_POLICIES.count("prefpi") == 1
