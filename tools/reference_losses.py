#!/usr/bin/env python3
"""Reference losses for tests/reference_losses.rs.

Usage:  python3 tools/reference_losses.py      (needs torch; any recent version)

Reads tests/fixtures/losses/<agent>.json (an agent's config, a batch and the agent's
initial parameters, written by `SUBGOAL_RECORD_LOSS_INPUTS=1 cargo test --release --test
reference_losses`), runs three updates of the agent's losses in PyTorch (float64) from those
very weights, and stores each update's losses under `reference` in the same file.

The losses and their order within an update are transcribed from the reference code's
formulas: CORL's `iql.py` and `td3_bc.py` (Tarasov et al., 2022) and Peng et al.'s AWR as
this project defines it (its module docs: TD(λ) returns given per row, batch-normalised
advantages, weights min(exp(A / β), 20), CORL's IQL Gaussian actor). The transcription is
this project's own; no reference code is copied. Optimizers are torch.optim.Adam with its
defaults, as in both references.
"""

import json
import pathlib

import torch

torch.set_default_dtype(torch.float64)
FIXTURES = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "losses"


class Ensemble(torch.nn.Module):
    """E same-shaped ReLU MLPs: layer i is x @ W_i + b_i, W_i [E, in, out], b_i [E, 1, out]."""

    def __init__(self, params, prefix):
        super().__init__()
        n = len([k for k in params if k.startswith(prefix + ".layers.") and k.endswith(".weight")])
        self.weights = torch.nn.ParameterList(
            [torch.nn.Parameter(params[f"{prefix}.layers.{i}.weight"].clone()) for i in range(n)]
        )
        self.biases = torch.nn.ParameterList(
            [torch.nn.Parameter(params[f"{prefix}.layers.{i}.bias"].clone()) for i in range(n)]
        )

    def forward(self, x):
        """[B, in] -> [E, B, out]."""
        x = x.unsqueeze(0)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = x @ w + b
            if i + 1 < len(self.weights):
                x = torch.relu(x)
        return x


def soft_update(target, online, tau):
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters()):
            t.mul_(1.0 - tau).add_(tau * o)


def gaussian_log_prob(mean, log_std, actions):
    """CORL's Normal(mean, exp(clamped log-std)).log_prob(a).sum(-1)."""
    std = torch.exp(log_std.clamp(-20.0, 2.0))
    return torch.distributions.Normal(mean, std).log_prob(actions).sum(-1)


def step(optimizer, loss):
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()


def iql(c, p, b, updates):
    gamma, tau = c.get("discount", 0.99), c.get("tau", 0.005)
    expectile, beta = c.get("expectile", 0.7), c.get("beta", 3.0)
    actor = Ensemble(p, "actor.Gaussian.net")
    log_std = torch.nn.Parameter(p["actor.Gaussian.log_std"].clone())
    critic, target = Ensemble(p, "critic.net"), Ensemble(p, "target_critic.net")
    value = Ensemble(p, "value.net")
    actor_opt = torch.optim.Adam(list(actor.parameters()) + [log_std], lr=c.get("actor_lr", 3e-4))
    critic_opt = torch.optim.Adam(critic.parameters(), lr=c.get("critic_lr", 3e-4))
    value_opt = torch.optim.Adam(value.parameters(), lr=c.get("value_lr", 3e-4))
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(actor_opt, c["actor_lr_cosine_steps"])
    sa = torch.cat([b["obs"], b["actions"]], -1)
    out = []
    for _ in range(updates):
        with torch.no_grad():
            next_v = value(b["next_obs"])[0, :, 0]
            target_q = target(sa)[:, :, 0].min(0).values
        # Value: the expectile regression of the target critic's Q on V (before the Q step).
        v = value(b["obs"])[0, :, 0]
        adv = target_q - v
        weight = torch.abs(expectile - (adv < 0).double())
        value_loss = torch.mean(weight * adv**2)
        step(value_opt, value_loss)
        # Critic: both heads on r + γ·m·V(s'), averaged over the twin; then the target.
        y = b["rewards"] + b["masks"] * gamma * next_v
        qs = critic(sa)[:, :, 0]
        critic_loss = sum(torch.mean((q - y) ** 2) for q in qs) / len(qs)
        step(critic_opt, critic_loss)
        soft_update(target, critic, tau)
        # Actor: advantage-weighted log-likelihood, weights clipped at 100.
        exp_adv = torch.exp(beta * adv.detach()).clamp(max=100.0)
        mean = torch.tanh(actor(b["obs"])[0])
        actor_loss = torch.mean(exp_adv * -gaussian_log_prob(mean, log_std, b["actions"]))
        step(actor_opt, actor_loss)
        schedule.step()
        out.append(
            {
                "value_loss": value_loss.item(),
                "critic_loss": critic_loss.item(),
                "actor_loss": actor_loss.item(),
            }
        )
    return out


def td3_bc(c, p, b, updates):
    gamma, tau, alpha = c.get("discount", 0.99), c.get("tau", 0.005), c.get("alpha", 2.5)
    assert c["policy_noise"] == 0.0, "the fixture case switches target smoothing noise off"
    freq = c.get("policy_freq", 2)
    actor, actor_t = Ensemble(p, "actor.net"), Ensemble(p, "target_actor.net")
    critic, critic_t = Ensemble(p, "critic.net"), Ensemble(p, "target_critic.net")
    actor_opt = torch.optim.Adam(actor.parameters(), lr=c.get("actor_lr", 3e-4))
    critic_opt = torch.optim.Adam(critic.parameters(), lr=c.get("critic_lr", 3e-4))
    out = []
    for it in range(1, updates + 1):
        with torch.no_grad():
            next_a = torch.tanh(actor_t(b["next_obs"])[0]).clamp(-1.0, 1.0)
            tq = critic_t(torch.cat([b["next_obs"], next_a], -1))[:, :, 0].min(0).values
            y = b["rewards"] + b["masks"] * gamma * tq
        qs = critic(torch.cat([b["obs"], b["actions"]], -1))[:, :, 0]
        critic_loss = torch.mean((qs[0] - y) ** 2) + torch.mean((qs[1] - y) ** 2)
        step(critic_opt, critic_loss)
        losses = {"critic_loss": critic_loss.item()}
        if it % freq == 0:
            pi = torch.tanh(actor(b["obs"])[0])
            q = critic(torch.cat([b["obs"], pi], -1))[0, :, 0]
            lmbda = alpha / q.abs().mean().detach()
            actor_loss = -lmbda * q.mean() + torch.mean((pi - b["actions"]) ** 2)
            step(actor_opt, actor_loss)
            soft_update(critic_t, critic, tau)
            soft_update(actor_t, actor, tau)
            losses["actor_loss"] = actor_loss.item()
        out.append(losses)
    return out


def awr(c, p, b, updates):
    beta, clip = c.get("beta", 1.0), c.get("weight_clip", 20.0)
    actor = Ensemble(p, "actor.net")
    log_std = torch.nn.Parameter(p["actor.log_std"].clone())
    value = Ensemble(p, "value.net")
    actor_opt = torch.optim.Adam(list(actor.parameters()) + [log_std], lr=c.get("actor_lr", 5e-5))
    value_opt = torch.optim.Adam(value.parameters(), lr=c.get("value_lr", 1e-3))
    returns = b["returns"]
    out = []
    for _ in range(updates):
        v = value(b["obs"])[0, :, 0]
        # Peng et al.'s code halves this mean; Adam's step is the same either way (up to its
        # ε), and the agent reports the plain mean.
        value_loss = torch.mean((returns - v) ** 2)
        adv = (returns - v).detach()
        adv = (adv - adv.mean()) / (adv.std(unbiased=False) + 1e-5)
        weights = torch.exp(adv / beta).clamp(max=clip)
        mean = torch.tanh(actor(b["obs"])[0])
        actor_loss = -torch.mean(weights * gaussian_log_prob(mean, log_std, b["actions"]))
        actor_opt.zero_grad()
        value_opt.zero_grad()
        (value_loss + actor_loss).backward()
        value_opt.step()
        actor_opt.step()
        out.append({"value_loss": value_loss.item(), "actor_loss": actor_loss.item()})
    return out


def main():
    for path in sorted(FIXTURES.glob("*.json")):
        f = json.loads(path.read_text())
        p = {
            q["name"]: torch.tensor(q["values"]).reshape(q["shape"]) for q in f["params"]
        }
        d = f["dims"]
        raw = f["batch"]
        b = {
            "obs": torch.tensor(raw["obs"]).reshape(-1, d["obs"]),
            "actions": torch.tensor(raw["actions"]).reshape(-1, d["act"]),
            "next_obs": torch.tensor(raw["next_obs"]).reshape(-1, d["obs"]),
            "rewards": torch.tensor(raw["rewards"]),
            "masks": torch.tensor(raw["masks"]),
            "returns": torch.tensor(raw["returns"]),
        }
        run = {"iql": iql, "td3_bc": td3_bc, "awr": awr}[f["agent"]]
        f["reference"] = run(f["config"], p, b, f["updates"])
        f["reference_by"] = f"tools/reference_losses.py, torch {torch.__version__}, float64"
        path.write_text(json.dumps(f, indent=1) + "\n")
        print(path.name, json.dumps(f["reference"]))


if __name__ == "__main__":
    main()
