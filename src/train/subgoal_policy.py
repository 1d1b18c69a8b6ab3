"""A policy exported by `subgoal export`, rebuilt in NumPy (and PyTorch, where installed).

    import subgoal_policy
    policy = subgoal_policy.load("exported")        # the folder `subgoal export --out` wrote
    a = policy.act(obs)                             # obs: (obs_dim,) or (n, obs_dim)
    a = policy.act(obs, goal)                       # goal-conditioned policies: goal (goal_dim,)
    env_a = policy.env_action(a)                    # [-1, 1] -> the env's action box
    net = policy.torch()                            # the same network as a torch.nn.Module

The folder holds `policy.json` (the layers, dims, env and action box), `policy.safetensors`
(the weights, float32, one [in, out] matrix and one [out] bias per layer) and this file. The
input is the raw observation followed by the raw goal: the training normaliser is folded into
the first layer. Hidden layers use `hidden_activation`, the last one tanh: actions in [-1, 1],
the deterministic action the framework evaluates with. Needs only NumPy.
"""

import json
import struct
from pathlib import Path

import numpy as np

FORMAT = "subgoal-policy/1"

_ACTIVATIONS = {
    "identity": lambda x: x,
    "relu": lambda x: np.maximum(x, 0.0),
    "tanh": np.tanh,
}


def read_safetensors(path):
    """The tensors of a safetensors file as float32 NumPy arrays, by name."""
    data = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    body = data[8 + n :]
    tensors = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        if info["dtype"] != "F32":
            raise ValueError(f"{path}: tensor {name} is {info['dtype']}, expected F32")
        begin, end = info["data_offsets"]
        tensors[name] = np.frombuffer(body[begin:end], dtype="<f4").reshape(info["shape"])
    return tensors


class Policy:
    def __init__(self, folder):
        folder = Path(folder)
        self.meta = json.loads((folder / "policy.json").read_text())
        if self.meta.get("format") != FORMAT:
            raise ValueError(f"{folder}/policy.json: format {self.meta.get('format')!r}, expected {FORMAT!r}")
        tensors = read_safetensors(folder / "policy.safetensors")
        self.layers = [
            (tensors[layer["weight"]], tensors[layer["bias"]]) for layer in self.meta["layers"]
        ]
        self.obs_dim = self.meta["obs_dim"]
        self.goal_dim = self.meta["goal_dim"]
        self.act_dim = self.meta["act_dim"]
        self.hidden = self.meta["hidden_activation"]
        self.output = self.meta["output_activation"]
        self.action_low = np.asarray(self.meta["action_low"], dtype=np.float32)
        self.action_high = np.asarray(self.meta["action_high"], dtype=np.float32)

    def _inputs(self, obs, goal):
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1
        obs = np.atleast_2d(obs)
        if obs.shape[1] != self.obs_dim:
            raise ValueError(f"obs has {obs.shape[1]} values per row, the policy takes {self.obs_dim}")
        if self.goal_dim:
            if goal is None:
                raise ValueError(f"this policy is goal-conditioned: pass a goal of {self.goal_dim} values")
            goal = np.atleast_2d(np.asarray(goal, dtype=np.float32))
            if goal.shape[1] != self.goal_dim:
                raise ValueError(f"goal has {goal.shape[1]} values, the policy takes {self.goal_dim}")
            goal = np.broadcast_to(goal, (obs.shape[0], self.goal_dim))
            obs = np.concatenate([obs, goal], axis=1)
        elif goal is not None:
            raise ValueError("this policy takes no goal")
        return obs, single

    def act(self, obs, goal=None):
        """The deterministic action(s) in [-1, 1] for `obs` (and `goal`)."""
        x, single = self._inputs(obs, goal)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            last = i == len(self.layers) - 1
            x = _ACTIVATIONS[self.output if last else self.hidden](x)
        x = x.astype(np.float32)
        return x[0] if single else x

    def env_action(self, action):
        """Maps [-1, 1] actions onto the env's action box, as the framework does."""
        a = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        return self.action_low + (a + 1.0) * 0.5 * (self.action_high - self.action_low)

    def torch(self):
        """The network as a torch.nn.Sequential over the same inputs (PyTorch needed)."""
        import torch

        acts = {"identity": torch.nn.Identity, "relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}
        modules = []
        for i, (w, b) in enumerate(self.layers):
            lin = torch.nn.Linear(w.shape[0], w.shape[1])
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(np.ascontiguousarray(w.T)))
                lin.bias.copy_(torch.from_numpy(np.array(b)))
            modules.append(lin)
            last = i == len(self.layers) - 1
            modules.append(acts[self.output if last else self.hidden]())
        return torch.nn.Sequential(*modules)


def load(folder):
    return Policy(folder)


def check(folder, atol=1e-4):
    """Compares `act` with the actions the framework computed at export (`reference.json`);
    returns the largest absolute difference, raising where it exceeds `atol`."""
    folder = Path(folder)
    policy = load(folder)
    ref = json.loads((folder / "reference.json").read_text())
    got = policy.act(np.asarray(ref["obs"], dtype=np.float32), None if not policy.goal_dim else np.asarray(ref["goal"], dtype=np.float32))
    worst = float(np.max(np.abs(got - np.asarray(ref["actions"], dtype=np.float32))))
    if worst > atol:
        raise AssertionError(f"{folder}: NumPy actions differ from the framework's by {worst}")
    return worst


if __name__ == "__main__":
    import sys

    folder = sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent
    print(f"max |numpy - subgoal| = {check(folder):.2e}")
