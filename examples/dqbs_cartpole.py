"""DQBS on CartPole: TorchRL's DQN recipe, ``sota-implementations/dqn/dqn_cartpole.py``
(TorchRL 0.14), with DQBS's sampler and loss. Its config is ``dqbs_cartpole.yaml`` beside it.

Diff it against TorchRL's script: the lines marked ``# DQBS`` are the port. The replay
buffer's ``BackwardSampler(stepwise=True)`` hands out one step of a chain per ``sample()``
call, and ``DQBSLoss`` takes DQN's Bellman loss on a chain's first step and the SARSA loss
on the steps that walk back through the episodes. So every ``buffer.backward_steps``
consecutive updates make one DQBS iteration, and ``loss.num_updates`` is a multiple of it.
The policy stores the action the env takes where Q-values tie (docs/port.md, "Tied greedy
actions"). TorchRL's ``utils_cartpole.py`` helpers are at the top of this file; its
checkpointing, video recording, ``timeit`` profiling, compile and cudagraph options are left
out.

    python examples/dqbs_cartpole.py                                   # 500k frames, as TorchRL's
    python examples/dqbs_cartpole.py collector.total_frames=20_000 collector.init_random_frames=1000
"""

from __future__ import annotations

import hydra
import torch.nn
import torch.optim
import tqdm
from omegaconf import DictConfig
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import Composite, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import (
    ExplorationType,
    RewardSum,
    StepCounter,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.envs.libs.gym import GymEnv
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import HardUpdate
from torchrl.record.loggers import generate_exp_name, get_logger

from torchrl_dqbs import BackwardSampler, DQBSLoss  # DQBS

torch.set_float32_matmul_precision("high")


def make_env(env_name="CartPole-v1", device="cpu"):
    env = GymEnv(env_name, device=device)
    env = TransformedEnv(env)
    env.append_transform(RewardSum())
    env.append_transform(StepCounter())
    return env


def make_dqn_model(env_name, device):
    proof_environment = make_env(env_name, device=device)
    input_shape = proof_environment.observation_spec["observation"].shape
    action_spec = proof_environment.full_action_spec["action"]
    mlp = MLP(
        in_features=input_shape[-1],
        activation_class=torch.nn.ReLU,
        out_features=action_spec.space.n,
        num_cells=[120, 84],
        device=device,
    )
    qvalue_module = QValueActor(
        module=mlp,
        spec=Composite(action=action_spec).to(device),
        in_keys=["observation"],
    )
    del proof_environment
    return qvalue_module


def eval_model(actor, test_env, num_episodes=3):
    test_rewards = torch.zeros(num_episodes, dtype=torch.float32)
    for i in range(num_episodes):
        td_test = test_env.rollout(
            policy=actor,
            auto_reset=True,
            auto_cast_to_device=True,
            break_when_any_done=True,
            max_steps=10_000_000,
        )
        reward = td_test["next", "episode_reward"][td_test["next", "done"]]
        test_rewards[i] = reward.sum()
    del td_test
    return test_rewards.mean()


def first_greedy_action(action):  # DQBS: the first of tied maxima, the action the env takes
    return torch.nn.functional.one_hot(action.argmax(-1), action.shape[-1]).to(action.dtype)


@hydra.main(config_path="", config_name="dqbs_cartpole", version_base="1.3")
def main(cfg: DictConfig):
    device = torch.device(cfg.device) if cfg.device else None
    if device is None:
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")

    # Make the components
    model = make_dqn_model(cfg.env.env_name, device=device)

    greedy_module = EGreedyModule(
        annealing_num_steps=cfg.collector.annealing_frames,
        eps_init=cfg.collector.eps_start,
        eps_end=cfg.collector.eps_end,
        spec=model.spec,
        device=device,
    )
    model_explore = TensorDictSequential(
        model,
        TensorDictModule(first_greedy_action, in_keys=["action"], out_keys=["action"]),  # DQBS
        greedy_module,
    )

    # Create the replay buffer
    replay_buffer = TensorDictReplayBuffer(
        pin_memory=False,
        storage=LazyTensorStorage(max_size=cfg.buffer.buffer_size, device=device),
        sampler=BackwardSampler(backward_steps=cfg.buffer.backward_steps, stepwise=True),  # DQBS
        batch_size=cfg.buffer.batch_size,
    )

    # Create the loss module
    loss_module = DQBSLoss(  # DQBS: was DQNLoss
        value_network=model,
        loss_function="l2",
        delay_value=True,
    )
    loss_module.make_value_estimator(gamma=cfg.loss.gamma, device=device)
    loss_module = loss_module.to(device)
    target_net_updater = HardUpdate(
        loss_module, value_network_update_interval=cfg.loss.hard_update_freq
    )

    # Create the optimizer
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.optim.lr)

    # Create the logger
    logger = None
    if cfg.logger.backend:
        exp_name = generate_exp_name("DQBS", f"CartPole_{cfg.env.env_name}")
        logger = get_logger(
            cfg.logger.backend,
            logger_name="dqbs",
            experiment_name=exp_name,
            wandb_kwargs={
                "config": dict(cfg),
                "project": cfg.logger.project_name,
                "group": cfg.logger.group_name,
            },
        )

    # Create the test environment
    test_env = make_env(cfg.env.env_name, "cpu")

    def update(sampled_tensordict):
        loss_td = loss_module(sampled_tensordict)
        q_loss = loss_td["loss"]
        optimizer.zero_grad()
        q_loss.backward()
        optimizer.step()
        target_net_updater.step()  # counts gradient steps, not DQBS iterations
        return q_loss.detach()

    # Create the collector
    collector = Collector(
        create_env_fn=make_env(cfg.env.env_name, "cpu"),
        policy=model_explore,
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=cfg.collector.total_frames,
        device="cpu",
        storing_device="cpu",
        max_frames_per_traj=-1,
        init_random_frames=cfg.collector.init_random_frames,
    )

    # Main loop
    collected_frames = 0
    num_updates = cfg.loss.num_updates
    batch_size = cfg.buffer.batch_size
    test_interval = cfg.logger.test_interval
    num_test_episodes = cfg.logger.num_test_episodes
    frames_per_batch = cfg.collector.frames_per_batch
    pbar = tqdm.tqdm(total=cfg.collector.total_frames)
    init_random_frames = cfg.collector.init_random_frames
    q_losses = torch.zeros(num_updates, device=device)

    c_iter = iter(collector)
    total_iter = len(collector)
    for i in range(total_iter):
        data = next(c_iter)

        metrics_to_log = {}
        pbar.update(data.numel())
        data = data.reshape(-1)
        current_frames = data.numel()

        replay_buffer.extend(data)
        collected_frames += current_frames
        greedy_module.step(current_frames)

        # Get and log training rewards and episode lengths
        episode_rewards = data["next", "episode_reward"][data["next", "done"]]
        if len(episode_rewards) > 0:
            episode_reward_mean = episode_rewards.mean().item()
            episode_length = data["next", "step_count"][data["next", "done"]]
            episode_length_mean = episode_length.sum().item() / len(episode_length)
            metrics_to_log.update(
                {
                    "train/episode_reward": episode_reward_mean,
                    "train/episode_length": episode_length_mean,
                }
            )

        if collected_frames < init_random_frames:
            if logger:
                logger.log_metrics(metrics_to_log, step=collected_frames)
            continue

        # optimization steps: every backward_steps consecutive ones make a DQBS iteration
        for j in range(num_updates):
            sampled_tensordict = replay_buffer.sample(batch_size)
            sampled_tensordict = sampled_tensordict.to(device)
            q_loss = update(sampled_tensordict)
            q_losses[j].copy_(q_loss)

        # Get and log q-values, loss, epsilon
        metrics_to_log.update(
            {
                "train/q_values": (data["action_value"] * data["action"]).sum().item()
                / frames_per_batch,
                "train/q_loss": q_losses.mean().item(),
                "train/epsilon": greedy_module.eps,
            }
        )

        # Get and log evaluation rewards
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            prev_test_frame = ((i - 1) * frames_per_batch) // test_interval
            cur_test_frame = (i * frames_per_batch) // test_interval
            final = collected_frames >= collector.total_frames  # TorchRL: current_frames
            if (i >= 1 and (prev_test_frame < cur_test_frame)) or final:
                model.eval()
                test_rewards = eval_model(model, test_env, num_test_episodes)
                model.train()
                metrics_to_log.update(
                    {
                        "eval/reward": test_rewards,
                    }
                )

        # Log all the information
        if logger:
            metrics_to_log["time/speed"] = pbar.format_dict["rate"]
            logger.log_metrics(metrics_to_log, step=collected_frames)

        # update weights of the inference policy
        collector.update_policy_weights_()

    collector.shutdown()
    if not test_env.is_closed:
        test_env.close()


if __name__ == "__main__":
    main()
