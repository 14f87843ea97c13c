"""The paper's Q-network (SPEC 4) in PyTorch, with the same layer names as pedreg's `qnet`
(conv1, conv2, fc1, fc2), so `safetensors.torch.load` output loads with `load_state_dict`."""

import json
import struct

import torch
from torch import nn


def config_from_safetensors(blob: bytes) -> dict:
    """The network config pedreg stores in the safetensors metadata (`pedreg_network`)."""
    (n,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8 : 8 + n])
    return json.loads(header["__metadata__"]["pedreg_network"])


class QNet(nn.Module):
    def __init__(self, c: dict):
        super().__init__()
        self.conv1 = nn.Conv2d(c["input_channels"], c["conv1_filters"], c["conv1_kernel"], c["conv1_stride"])
        self.conv2 = nn.Conv2d(c["conv1_filters"], c["conv2_filters"], c["conv2_kernel"], c["conv2_stride"])
        side1 = (c["input_size"] - c["conv1_kernel"]) // c["conv1_stride"] + 1
        side2 = (side1 - c["conv2_kernel"]) // c["conv2_stride"] + 1
        self.fc1 = nn.Linear(c["conv2_filters"] * side2 * side2, c["hidden"])
        # A dueling head's last layer gives the advantages and then the state value.
        self.actions, self.dueling = c["actions"], c.get("dueling", False)
        self.fc2 = nn.Linear(c["hidden"], c["actions"] + int(self.dueling))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.conv1(x))
        x = torch.relu(self.conv2(x))
        x = torch.relu(self.fc1(x.flatten(1)))
        head = self.fc2(x)
        if not self.dueling:
            return head
        advantages, value = head[:, : self.actions], head[:, self.actions :]
        return value + advantages - advantages.mean(1, keepdim=True)


def paper_config(size: int) -> dict:
    return dict(input_channels=3, input_size=size, conv1_filters=16, conv1_kernel=8, conv1_stride=4,
                conv2_filters=32, conv2_kernel=4, conv2_stride=2, hidden=256, actions=4)


def images_to_input(images_u8: torch.Tensor) -> torch.Tensor:
    """u8 CHW images to the network input: f32 scaled by 1/255 (as qnet does)."""
    return images_u8.to(torch.float32) / 255.0
