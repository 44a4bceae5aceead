"""The learner benchmark: a diagnostic of PPO itself, reported apart from the paper's results.

    python learner.py --run-dir runs/learner/default_s0 --ppo-seed 0
    python plots.py ablation runs/learner                                 # its tables and curves

The paper's agents never train against FloBot. Here PPO starts from a checkpoint (the committed
clone) and trains directly against FloBot (or any agent spec, or itself); the policy is saved and
scored against FloBot on evaluation maps at fixed sample counts and CPU minutes, so arms (PPO
settings) compare per sample and per CPU-hour. Each run directory resumes from its state.pt.
"""
from __future__ import annotations

import copy
import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn

import evaluate
import generals_env
import nets
import options
import pipeline
import ppo
import rewards
from options import option, reused

# the self-play opponents of the learner -> its seats (samples per game tick: one per learner seat);
# any other --opponent is an agent spec of evaluate.py (flobot, a checkpoint, ...) in seat 1
SELF_PLAY_SEATS = {"self": (0, 1), "self-one-seat": (0,)}
@dataclass
class LearnerConfig:
    """Every flag of ``python learner.py``."""
    run_dir: str = option("runs/learner/default_s0", "run directory: learner.json, state.pt, policy_<samples>.pt, "
                                                     "logs/train.csv", "run", runtime=True)
    start: str = option("", "the ConvPolicy checkpoint PPO starts from, e.g. runs/generals_1m/bc.pt (the 1M run's "
                            "FloBot clone, where the benchmark's arms start) (default: '', the one the run "
                            "directory's learner.json names; a new run must give it)", "run",
                        from_record="learner.json")
    device: str = reused(pipeline.GeneralsConfig, "device", hasp_ppo=None)
    threads: int = reused(pipeline.GeneralsConfig, "threads", 1)
    precision: str = reused(pipeline.GeneralsConfig, "precision", hasp_ppo=None)
    compile: str = option("auto", "torch.compile the network's passes in training: on, off, or auto (on where a "
                                  "compiler is at hand); its compiling is counted in the CPU minutes", "run",
                          choices=list(nets.COMPILE_CHOICES), runtime=True)
    progress: bool = reused(pipeline.GeneralsConfig, "progress")
    ppo_seed: int = option(0, "seeds torch and the training maps (streams 1000 + ppo_seed, never the evaluation's)",
                           "run", minimum=0)
    opponent: str = option("flobot", "whom PPO trains against: an agent spec of evaluate.py in seat 1 (flobot, a "
                                     "checkpoint, ...), self (self-play, both seats' trajectories as data) or "
                                     "self-one-seat (the same games, seat 1 played by a copy of the policy "
                                     "refreshed every iteration, only seat 0's trajectories as data)", "run",
                           before="flobot")
    eval_opponent: str = option("flobot", "the agent spec every milestone is scored against", "run", before="flobot")
    samples: int = option(4_000_000, "training budget in samples (an annealed learning rate reaches 0 there)",
                          "budget", minimum=1)
    stop_samples: int = option(0, "stop training after this many samples, the learning rate's schedule still "
                                  "that of --samples (0: stop at --samples); a rerun with more goes on", "budget",
                               minimum=0, runtime=True)
    minutes: float = option(60.0, "training budget in CPU minutes of this process, evaluations excluded; training "
                                  "stops at whichever budget ends first", "budget", above=0, runtime=True)
    eval_samples: str = option("0,250000,500000,1000000,2000000,4000000",
                               "sample counts at which the policy is saved and scored", "budget", runtime=True)
    eval_minutes: str = option("15,30,45,60", "training CPU minutes at which the policy is saved and scored",
                               "budget", runtime=True)
    eval_games: int = option(200, "games against FloBot per score (seats alternated)", "budget",
                             minimum=2, runtime=True)
    eval_seed: int = option(7, "seed of the evaluation maps", "budget", minimum=0)
    save_every: int = option(20, "iterations between saves of the resumable state", "budget", minimum=1, runtime=True)
    max_ticks: int = reused(pipeline.GeneralsConfig, "max_ticks")
    step_penalty: float = reused(pipeline.GeneralsConfig, "step_penalty")
    shaping: float = reused(pipeline.GeneralsConfig, "shaping", group="game")
    shaping_terms: str = option("army,land,cities", "the potential's terms the shaping uses, comma-separated "
                                                    "(rewards.POTENTIAL_TERMS, each at its own weight)", "game",
                                before="army,land,cities")
    n_envs: int = reused(pipeline.GeneralsConfig, "n_envs", group="ppo")
    n_steps: int = reused(pipeline.GeneralsConfig, "n_steps", group="ppo", hasp_ppo=None)
    update_epochs: int = reused(pipeline.GeneralsConfig, "update_epochs", 2, group="ppo")
    n_minibatches: int = reused(pipeline.GeneralsConfig, "n_minibatches", 4, group="ppo")
    lr: float = reused(pipeline.GeneralsConfig, "lr", group="ppo")
    anneal_lr: bool = option(True, "anneal the learning rate linearly to 0 at --samples", "ppo", ppo="anneal_lr")
    lr_warmup: int = reused(pipeline.GeneralsConfig, "lr_warmup", group="ppo")
    clip_coef: float = reused(pipeline.GeneralsConfig, "clip_coef", group="ppo")
    clip_vloss: bool = reused(pipeline.GeneralsConfig, "clip_vloss", group="ppo")
    target_kl: float = reused(pipeline.GeneralsConfig, "target_kl", group="ppo")
    ent_coef: float = reused(pipeline.GeneralsConfig, "ent_coef", group="ppo")
    vf_coef: float = reused(pipeline.GeneralsConfig, "vf_coef", group="ppo")
    gamma: float = option(0.995, "discount", "ppo", above=0, maximum=1, ppo="gamma")
    gae_lambda: float = reused(pipeline.GeneralsConfig, "gae_lambda", group="ppo")
    max_grad_norm: float = reused(pipeline.GeneralsConfig, "max_grad_norm", group="ppo")
    critic_warmup: int = reused(pipeline.GeneralsConfig, "critic_warmup", group="ppo")
    kl_coef: float = option(0.0, "weight of KL(policy || the start checkpoint) (0: off)", "ppo", minimum=0,
                            ppo="kl_coef")
    adv_keep: float = reused(pipeline.GeneralsConfig, "adv_keep", group="ppo")
    ema_decay: float = option(0.0, "the saved and scored policy is an EMA of the weights, this decay per step "
                                   "(0: the weights themselves)", "ppo", minimum=0, maximum=0.9999, ppo="ema_decay")
    value_lr_scale: float = reused(pipeline.GeneralsConfig, "value_lr_scale", group="ppo", before=1.0)
    norm_returns: bool = option(False, "divide the training reward by a running std of the discounted return "
                                       "(return normalisation, ppo.ReturnScale)", "ppo", before=False)


def learner_key(cfg: LearnerConfig) -> dict:
    """The fields that make a learner run what it is (a resumed run must not change them)."""
    # a flag added later is left out at the value runs made before it had: they keep their key
    runtime, before = options.runtime_fields(LearnerConfig), options.later_values(LearnerConfig)
    key = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in runtime and before.get(k, ...) != v}
    key["start_digest"] = nets.file_digest(cfg.start)
    if not cfg.anneal_lr:
        key.pop("samples")  # only the schedule depends on it: a constant-rate run may be extended
    for name in ("opponent", "eval_opponent"):  # an opponent checkpoint is what it holds, not its path
        spec = getattr(cfg, name).removeprefix("greedy:")
        if Path(spec).is_file():
            key[f"{name}_digest"] = nets.file_digest(spec)
    return key


def learner_seats(cfg: LearnerConfig) -> tuple[int, ...]:
    """The seats PPO plays (and trains on): both in self-play, else seat 0."""
    return SELF_PLAY_SEATS.get(cfg.opponent, (0,))


def learner_batch(cfg: LearnerConfig) -> int:
    """Samples per PPO iteration: every learner seat of every game, each rollout step."""
    return cfg.n_envs * cfg.n_steps * len(learner_seats(cfg))


def learner_ppo_config(cfg: LearnerConfig, precision: str, compiled: bool) -> ppo.PPOConfig:
    batch = learner_batch(cfg)
    return ppo.config_of(cfg, seed=1000 + cfg.ppo_seed, iterations=-(-cfg.samples // batch), precision=precision,
                         compile=compiled)


class LearnerRun:
    """One run directory of the learner benchmark: learner.json (the settings' key, a score against
    FloBot at each milestone, ``final``), state.pt (weights, Adam's state, the EMA, the return scale,
    iteration, the per-iteration history and the clock: all a rerun needs to resume),
    policy_<samples>.pt at each milestone and logs/train.csv."""

    def __init__(self, cfg: LearnerConfig):
        cfg = pipeline.from_record(cfg)
        self.cfg, self.dir = cfg, Path(cfg.run_dir)
        (self.dir / "logs").mkdir(parents=True, exist_ok=True)
        nets.remove_stale_temp_files(self.dir)
        self.precision = nets.resolve_precision(cfg.precision, cfg.device)
        self.compiled = nets.resolve_compile(cfg.compile, cfg.device)
        self.record_path, self.state_path = self.dir / "learner.json", self.dir / "state.pt"
        self.key = learner_key(cfg)
        self.record = (pipeline.read_json(self.record_path, "learner record") if self.record_path.exists()
                       else dict(key=self.key, points=[]))
        changed = [k for k in self.key if self.record["key"].get(k) != self.key[k]]
        if changed:
            raise ValueError(f"{self.dir} was trained with other settings ("
                             f"{', '.join(pipeline.flag(k) for k in changed)}: "
                             f"{', '.join(repr(self.record['key'].get(k)) for k in changed)}); use another --run-dir")
        self.record["config"] = dataclasses.asdict(cfg)
        self.net = nets.load_checkpoint(cfg.start, expected_class="ConvPolicy")[0]
        self.ema = copy.deepcopy(self.net) if cfg.ema_decay else None
        self.ppo_cfg = learner_ppo_config(cfg, self.precision, self.compiled)
        reward = rewards.GeneralsReward(cfg.step_penalty, shaping=cfg.shaping, gamma=cfg.gamma,
                                        terms=cfg.shaping_terms)
        self.reward_fn = ppo.ReturnScale(reward, cfg.gamma) if cfg.norm_returns else reward
        self.history, self.optimizer_state, self.iteration, self.clock = [], None, 0, pipeline.LearnerClock()
        if self.state_path.exists():
            state = nets.load_plain(self.state_path, "learner state")
            self.net.load_state_dict(state["net"])
            if self.ema is not None:
                self.ema.load_state_dict(state["ema"])
            self.optimizer_state, self.iteration, self.history = state["optimizer"], state["iteration"], state["history"]
            self.clock = pipeline.LearnerClock(state["train_seconds"], state["cpu_seconds"])
            if cfg.norm_returns:
                self.reward_fn.load_state_dict(state["return_scale"])
            print(f"resuming {self.dir} at iteration {self.iteration} "
                  f"({self.iteration * learner_batch(cfg):,} samples, {self.clock.cpu / 60:.1f} CPU minutes)")
        self.opponent_net = copy.deepcopy(self.net) if cfg.opponent == "self-one-seat" else None
        self.opponent_agents = self.opponents()   # a wrong --opponent or --eval-opponent fails here, not later
        evaluate.agent_factory(cfg.eval_opponent, cfg.device, cfg.eval_seed, self.precision)
        self.sample_marks = pipeline.milestones(cfg.eval_samples, "--eval-samples")
        self.minute_marks = pipeline.milestones(cfg.eval_minutes, "--eval-minutes")
        self.scored = {p["samples"] for p in self.record["points"]}

    def opponents(self) -> list[ppo.Agent]:
        """The agents in the seats the learner does not play (none in self-play)."""
        cfg = self.cfg
        if cfg.opponent == "self":
            return []
        if cfg.opponent == "self-one-seat":
            return [nets.PolicyAgent(self.opponent_net, cfg.n_envs, 1, cfg.device, precision=self.precision)]
        make = evaluate.agent_factory(cfg.opponent, cfg.device, self.ppo_cfg.seed, self.precision)
        if make.channels not in (0, generals_env.N_MEMORY_CHANNELS):
            raise ValueError(f"--opponent {cfg.opponent} reads {make.channels} planes; the learner's games give "
                             f"the {generals_env.N_MEMORY_CHANNELS} memory planes")
        return [make(cfg.n_envs, 1)]

    @property
    def policy(self) -> nn.Module:
        """What is saved and scored: the EMA of the weights where there is one."""
        return self.net if self.ema is None else self.ema

    def finished(self) -> bool:
        budget = min(self.cfg.samples, self.cfg.stop_samples or self.cfg.samples)
        return bool(self.history) and (self.history[-1]["samples"] >= budget
                                       or self.clock.cpu >= self.cfg.minutes * 60)

    def score(self, samples: int, minute_mark: float | None = None) -> None:
        """Save the policy as policy_<samples>.pt and score it against --eval-opponent on the evaluation maps."""
        cfg, name = self.cfg, f"policy_{samples}.pt"
        nets.save_checkpoint(self.dir / name, self.policy, dict(learner=self.key, samples=samples,
                                                               cpu_seconds=self.clock.cpu))
        result = evaluate.match(str(self.dir / name), cfg.eval_opponent, cfg.eval_games, cfg.eval_seed, cfg.max_ticks,
                                cfg.step_penalty, cfg.device, precision=self.precision)
        self.record["points"] = sorted([p for p in self.record["points"] if p["samples"] != samples] + [dict(
            samples=samples, minute_mark=minute_mark, policy=name, train_seconds=self.clock.wall,
            cpu_seconds=self.clock.cpu, precision=self.precision, compiled=self.compiled,
            **{k: result[k] for k in ("games", "wins", "draws", "losses", "score", "win_rate", "win_ci")})],
            key=lambda p: p["samples"])
        self.scored.add(samples)
        pipeline.write_json(self.record_path, self.record)
        print(f"  {samples:>9,} samples, {self.clock.cpu / 60:5.1f} CPU min: {evaluate.describe(result)}")

    def save_state(self, optimizer: torch.optim.Optimizer) -> None:
        nets.atomic_write(self.state_path, lambda f: torch.save(dict(
            net=self.net.state_dict(), ema=None if self.ema is None else self.ema.state_dict(),
            optimizer=optimizer.state_dict(), iteration=self.iteration, history=self.history,
            train_seconds=self.clock.wall, cpu_seconds=self.clock.cpu,
            return_scale=self.reward_fn.state_dict() if self.cfg.norm_returns else None), f))

    def after_iteration(self, row: dict, net: nn.Module, optimizer: torch.optim.Optimizer) -> bool:
        """ppo.train's hook: log, save the state now and then, score at the milestones; True ends training."""
        self.clock.tick()
        before = self.history[-1]["cpu_seconds"] if self.history else 0.0
        self.iteration = row["iteration"]
        self.history.append(dict(row, train_seconds=self.clock.wall, cpu_seconds=self.clock.cpu))
        nets.write_csv(self.dir / "logs" / "train.csv", self.history)
        if self.opponent_net is not None:
            self.opponent_net.load_state_dict(net.state_dict())  # seat 1 plays the latest policy
        batch = learner_batch(self.cfg)
        passed = [m for m in self.sample_marks if row["samples"] - batch < m <= row["samples"]]
        minutes = [m for m in self.minute_marks if before < m * 60 <= self.clock.cpu]
        done = self.finished()
        if done or passed or minutes or self.iteration % self.cfg.save_every == 0:
            self.save_state(optimizer)
        if (done or passed or minutes) and row["samples"] not in self.scored:
            self.score(row["samples"], minutes[-1] if minutes else None)
        self.clock.resume()  # the evaluation's time is not training time
        return done

    def train(self) -> dict:
        """Score the start, train to the budget (resuming where the state left off), score the end."""
        cfg = self.cfg
        if 0 in self.sample_marks and 0 not in self.scored:
            self.score(0)
        if not self.finished():
            env = generals_env.GeneralsEnv(cfg.n_envs, max_ticks=cfg.max_ticks, seed=self.ppo_cfg.seed, memory=True)
            reference = nets.load_checkpoint(cfg.start, expected_class="ConvPolicy")[0] if cfg.kl_coef else None
            self.clock.resume()
            ppo.train(env, self.net, self.ppo_cfg, learner_seats=learner_seats(cfg),
                      opponents=self.opponent_agents, reward_fn=self.reward_fn, reference=reference,
                      desc=f"learn {self.dir.name}", progress=cfg.progress,
                      start_iteration=self.iteration, optimizer_state=self.optimizer_state, ema_net=self.ema,
                      on_iteration=self.after_iteration)
        if self.history and self.history[-1]["samples"] not in self.scored:
            self.score(self.history[-1]["samples"])
        self.record["final"] = self.record["points"][-1]
        pipeline.write_json(self.record_path, self.record)
        return self.record


def summary(cfg: LearnerConfig) -> str:
    """Train, resumably, and score at the milestones -> the final point in one line."""
    final = LearnerRun(cfg).train()["final"]
    return (f"{cfg.run_dir}: {final['samples']:,} samples, {final['cpu_seconds'] / 60:.1f} CPU min, "
            f"{final['wins']}/{final['games']} wins against "
            f"{'FloBot' if cfg.eval_opponent == 'flobot' else cfg.eval_opponent} ({final['win_rate']:.1%})")


def sweep_inputs(cfg: LearnerConfig) -> list[Path]:
    """Every file an arm reads: the start checkpoint and those of its opponents' specs."""
    specs, cfg = {cfg.opponent, cfg.eval_opponent} - set(SELF_PLAY_SEATS), pipeline.from_record(cfg)
    return [Path(cfg.start), *(f for spec in sorted(specs) for f in evaluate.spec_shipment(spec)[2].values())]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["sweep"]:
        return pipeline.benchmark_sweep(LearnerConfig, argv[1:], "Arms of the learner benchmark on several seeds "
                                        "(--seeds: each arm's --ppo-seed).", summary, sweep_inputs, seed_flag="--ppo-seed")
    return pipeline.benchmark_main(LearnerConfig, argv, "The learner benchmark: PPO from a checkpoint trained "
                                   "directly against FloBot, scored against FloBot on evaluation maps at fixed "
                                   "sample counts and CPU minutes (a diagnostic, not a paper result). Its arms x seeds in one "
                                   "command: learner.py sweep --help.", summary)


if __name__ == "__main__":
    sys.exit(main())
