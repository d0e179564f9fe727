"""The PPO core every learner in kix shares (CleanRL / torch-ac style).

Collecting experience is the caller's job; this module only turns a batch of
experience into parameter updates and returns a dict of logs. It does no I/O.

The model is abstracted as an ``evaluate(indices)`` function that returns, for the
given sample indices, the new log-probabilities of the actions taken, the policy's
entropy and the value estimates. A CNN skill indexes a tensor of observations; the
meta-policy rebuilds the candidate graphs of the chosen decisions. Both share the
clipped surrogate, the value loss, the entropy bonus and GAE below.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import torch

from kix_cli.learning.packed_adam import PackedAdam, clip_and_step
from kix_cli.learning.ppo_config import PPOConfig


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    last_values: np.ndarray,
    gamma: float | np.ndarray,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over a (T, N) rollout.

    ``dones[t]`` says the episode ended *after* step t (no bootstrap from t+1);
    ``last_values`` (N,) bootstraps the step after the rollout. ``gamma`` may be a
    (T, N) array: the discount from step t to step t+1, for steps that last several
    time units (the meta level's interactions). Returns ``(advantages, returns)``,
    both (T, N) float32.
    """
    gammas = np.broadcast_to(np.asarray(gamma, dtype=np.float32), np.shape(rewards))
    rewards = np.asarray(rewards, dtype=np.float32)
    steps = rewards.shape[0]
    advantages = np.zeros_like(rewards)
    last_gae = np.zeros(rewards.shape[1:], dtype=np.float32)
    next_values = np.asarray(last_values, dtype=np.float32)
    for t in reversed(range(steps)):
        not_done = 1.0 - np.asarray(dones[t], dtype=np.float32)
        delta = rewards[t] + gammas[t] * next_values * not_done - values[t]
        last_gae = delta + gammas[t] * gae_lambda * not_done * last_gae
        advantages[t] = last_gae
        next_values = values[t]
    return advantages, advantages + np.asarray(values, dtype=np.float32)


def segment_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    gamma: float,
    gae_lambda: float,
    last_value: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE of one finished segment (a single trajectory that ends after its last step)."""
    rewards = np.asarray(rewards, dtype=np.float32)[:, None]
    values = np.asarray(values, dtype=np.float32)[:, None]
    dones = np.zeros_like(rewards)
    advantages, returns = compute_gae(
        rewards, values, dones, np.array([last_value], np.float32), gamma, gae_lambda
    )
    return advantages[:, 0], returns[:, 0]


Evaluate = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


def categorical_logprob_entropy(
    logits: torch.Tensor, actions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``Categorical(logits=logits)``'s ``log_prob(actions)`` and ``entropy()``, the
    same operations bit for bit (values and gradients; a test checks) without the
    distribution object, whose construction and argument checks cost as much again
    as the arithmetic on a minibatch."""
    normalized = logits - logits.logsumexp(dim=-1, keepdim=True)
    logprobs = normalized.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    probs = torch.softmax(normalized, dim=-1)
    floor = torch.finfo(normalized.dtype).min
    entropy = -(torch.clamp(normalized, min=floor) * probs).sum(-1)
    return logprobs, entropy


def categorical_evaluate(
    policy: torch.nn.Module, obs: torch.Tensor, actions: torch.Tensor
) -> Evaluate:
    """``evaluate`` for an actor-critic returning (logits, value) on stored observations."""

    def evaluate(idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        logits, value = policy(obs[idx])
        logprobs, entropy = categorical_logprob_entropy(logits, actions[idx])
        return logprobs, entropy, value

    return evaluate


def ppo_update(
    evaluate: Evaluate,
    optimizer: torch.optim.Optimizer,
    parameters: Iterable[torch.nn.Parameter],
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    config: PPOConfig,
    generator: torch.Generator,
) -> dict[str, float]:
    """Run ``config.epochs`` passes of clipped-surrogate PPO over one batch.

    ``evaluate(indices)`` gives ``(logprobs, entropy, values)`` for those samples
    under the current parameters. Returns the mean losses and the diagnostics CleanRL
    logs (``approx_kl``, ``clipfrac``, ``explained_variance``).
    """
    parameters = list(parameters)
    size = int(old_logprobs.shape[0])
    if size == 0:
        raise ValueError("ppo_update needs at least one sample")
    minibatch = max(1, min(config.minibatch_size, size))
    sums = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0}
    clipped = 0.0
    updates = 0
    final_values = torch.zeros(size)  # values seen in the last epoch, for diagnostics
    for epoch in range(config.epochs):
        order = torch.randperm(size, generator=generator)
        for start in range(0, size, minibatch):
            idx = order[start : start + minibatch]
            logprobs, entropy, values = evaluate(idx)
            log_ratio = logprobs - old_logprobs[idx]
            ratio = log_ratio.exp()
            adv = advantages[idx]
            if config.normalize_advantages and len(idx) > 1:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            surrogate = torch.max(
                -adv * ratio, -adv * ratio.clamp(1 - config.clip, 1 + config.clip)
            ).mean()
            value_loss = 0.5 * (values - returns[idx]).pow(2).mean()
            entropy_mean = entropy.mean()
            loss = surrogate + config.value_coef * value_loss - config.entropy_coef * entropy_mean
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            # torch's foreach clipping and step, on one packed buffer where the
            # optimiser is adam()'s: the same numbers (tests/test_optim.py).
            clip_and_step(optimizer, parameters, config.max_grad_norm)
            with torch.no_grad():
                sums["policy_loss"] += float(surrogate)
                sums["value_loss"] += float(value_loss)
                sums["entropy"] += float(entropy_mean)
                sums["approx_kl"] += float(((ratio - 1) - log_ratio).mean())
                clipped += float(((ratio - 1).abs() > config.clip).float().mean())
                if epoch == config.epochs - 1:
                    final_values[idx] = values.detach()
            updates += 1
    logs = {f"losses/{k}": v / updates for k, v in sums.items()}
    logs["losses/clipfrac"] = clipped / updates
    logs["losses/explained_variance"] = explained_variance(final_values, returns)
    return logs


def adam(parameters: Iterable[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam as every learner here uses it: CleanRL's eps of 1e-5, and torch's foreach
    implementation (which torch picks only on GPUs by default) run on packed buffers
    (:class:`~kix_cli.learning.packed_adam.PackedAdam`). On CPU the foreach step took
    about half the time of the per-tensor loop on these networks' many small tensors,
    and the packed one about half of foreach's with clipping, all with the same
    numbers (``tests/test_optim.py``)."""
    return PackedAdam(parameters, lr=lr, eps=1e-5)


def use_foreach(optimizer: torch.optim.Optimizer) -> None:
    """Switch a restored optimiser to the foreach implementation: a checkpoint brings
    back the setting it was saved with in ``param_groups`` (none in older ones, fused
    for a meta-policy saved while it was, which torch refuses beside foreach)."""
    for group in optimizer.param_groups:
        group["foreach"] = True
        if group.get("fused"):
            group["fused"] = None


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """1 - Var[target - predicted] / Var[target]; nan when the target is constant."""
    var = float(target.var()) if target.numel() > 1 else 0.0
    if var == 0.0:
        return float("nan")
    return 1.0 - float((target - predicted).var()) / var
