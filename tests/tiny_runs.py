"""Overrides shared by the tests that run real, tiny trainings: a VoteNet small enough for a few CPU
steps, and 64 x 80 synthetic images. Each test adds its cascade, scene counts and trainer keys."""

TINY_PROPOSER = [
    "proposer=votenet_small",
    "data.num_points=1024",
    "data.batch_size=2",
    "data.num_workers=0",
    "proposer.network.backbone.num_points=[128,64,32,16]",
    "proposer.network.backbone.num_neighbours=[8,8,8,8]",
    "proposer.network.proposal_head.num_proposals=16",
]

TINY_IMAGES = [
    "data.synthesize.height=64",
    "data.synthesize.width=80",
    "data.augmentation.short_side_range=[56,72]",
    "data.eval_short_side=64",
]


def free_port() -> int:
    """A TCP port free on this machine now, for a process group's rendezvous."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as handle:
        handle.bind(("127.0.0.1", 0))
        return handle.getsockname()[1]
