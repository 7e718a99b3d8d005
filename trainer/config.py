"""``TrainConfig``: every option of a training run (one docstring per field, the CLI is generated from it), the
paper's per-family defaults (Table 3), and :func:`resolve`, which fills them in and refuses what cannot run."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch

from trainer.envs import METAWORLD_OBS_MODES, parse_env_id
from trainer.queries import SAMPLINGS
from trainer.sac import INITS as SAC_INITS
from trainer.teachers import FITTED_PREFIX, PRESETS, load_fitted_teacher

LOOPS = ("synchronous", "pipelined")
DEVICES = ("auto", "cpu", "cuda")
SURF_CROP = 5
"""SURF's temporal crop: unlabelled segments are stored this many steps longer on each side (Table 4)."""

ALGOS = ("sac", "pebble", "adloss", "surf", "rdynamics", "l2embedding", "bisim", "tloss", "adloss-tloss")


@dataclass
class TrainConfig:
    """``prefstudy train``: one run of SAC, PEBBLE, ADLoss or a baseline with a scripted teacher. Unset (None) fields
    take the paper's value for the env's family (Table 3): see :func:`resolve`."""

    algo: str = "adloss"
    """Algorithm: sac (SAC on the true reward, the upper bound), pebble, adloss (PEBBLE + action distances), or a
    baseline: surf, rdynamics, l2embedding, bisim, tloss, adloss-tloss (docs/baselines.md)."""
    env: str = "metaworld/window-open"
    """Environment id, e.g. metaworld/door-open or dmc/quadruped-lift-front-right-leg."""
    metaworld_obs: str = "goal-observable"
    """Meta-World observation mode: goal-observable (v3 MT1: goal xyz in obs[36:39], 50 fixed placements) or
    goal-hidden (goal zeroed, a new placement drawn at every reset, as B-Pref and SURF ran Meta-World). DMC ignores
    it."""
    teacher: str = "oracle"
    """Scripted teacher preset: oracle, mistake, noisy, skip, myopic, equal; or a teacher fitted to people,
    fitted:FILE[#participant] (a prefstudy fit-teacher file; the pooled fit when no participant is named). A fitted
    teacher's absolute path, sha256 and parameters are recorded in config.json (teacher_fitted); resuming with a
    changed file is refused."""
    steps: int = 1_000_000
    """Environment steps in total."""
    feedback_budget: int | None = None
    """Maximum number of queries (Meta-World 2000, DMC 1000)."""
    queries_per_session: int | None = None
    """Queries per feedback session M (Meta-World 25, DMC 100)."""
    feedback_every: int | None = None
    """Env steps between feedback sessions K (Meta-World 5000, DMC quadruped 30000)."""
    seed_steps: int = 1000
    """Random-action steps at the start."""
    pretrain_steps: int = 9000
    """Unsupervised pre-training steps with the k-NN state-entropy reward (seed + pre-training = 10000)."""
    eval_every: int = 10_000
    """Env steps between evaluations."""
    eval_episodes: int = 10
    """Episodes per evaluation (deterministic actions; success = success at any step)."""
    seed: int = 0
    """Seed of everything: envs, networks, sampling, teacher."""
    out: str | None = None
    """Run directory (default runs/<algo>-<env>-s<seed>)."""
    resume: bool = False
    """Continue the run in --out from its last checkpoint."""
    segment_length: int = 50
    """Steps per queried segment."""
    sampling: str = "disagreement"
    """Query selection after the first (uniform) round: uniform, disagreement or entropy."""
    reward_epochs: int = 10
    """Maximum reward-model epochs per feedback session (early stop at 97% accuracy)."""
    reward_batch: int = 128
    """Reward-model minibatch of labelled pairs."""
    reward_lr: float = 3e-4
    """Reward-model Adam learning rate."""
    ensemble: int = 3
    """Reward-model ensemble members."""
    lambda_ad: float = 20.0
    """Weight of the action-distance loss in Eq. 8 (Table 5)."""
    ad_window: int = 5
    """Recent trajectories k the action-distance dataset is built from (Table 5)."""
    ad_target: str = "raw"
    """Action-distance target: raw (|j-i| as Eq. 7 is written) or normalized (|j-i| / (T-1))."""
    ad_batch: int = 256
    """State pairs per member per reward-model step for the action-distance loss."""
    knn_k: int = 5
    """k of the k-NN state-entropy reward during pre-training."""
    reset_updates: int = 100
    """SAC updates right after the critic reset that ends pre-training."""
    query_window: int = 100
    """Segments are drawn from this many most recent complete episodes."""
    hidden: int | None = None
    """SAC hidden units (Meta-World 256, DMC 1024)."""
    depth: int | None = None
    """SAC hidden layers (Meta-World 3, DMC 2)."""
    batch_size: int | None = None
    """SAC batch size (Meta-World 512, DMC 1024)."""
    lr: float | None = None
    """SAC learning rate (Meta-World 3e-4, DMC quadruped 1e-4)."""
    checkpoint_every: int = 10_000
    """Env steps between checkpoints (taken at the next episode end)."""
    threads: int = 0
    """torch threads (0 = all cores)."""
    progress: bool = True
    """Show a progress bar."""
    tensorboard: str | None = None
    """Also write metrics.csv's and feedback.csv's rows as TensorBoard event files into this directory (one run per
    directory, recorded in DIR/prefstudy-run.json: a DIR of another run is refused; the CSVs stay the source of
    truth)."""
    precision: str = "float32"
    """SAC update matmul precision: float32, or bfloat16 (faster on CPUs with bfloat16 matrix instructions, AMX or
    AVX512-BF16; learning parity not yet shown: docs/benchmarks.md, "bfloat16 parity")."""
    sac_init: str = "orthogonal"
    """Initial weights of SAC's actor and critic: orthogonal (zero biases, as B-Pref initialises them) or torch
    (torch's default per-layer uniform init, what runs made before this option used)."""
    device: str = "auto"
    """Where networks, optimiser state and sampled batches live: auto (cuda when available, else cpu), cpu or
    cuda. The replay buffer stays in host memory."""
    loop: str = "synchronous"
    """With people in the loop: synchronous (the paper's: the agent stops while a session is labelled) or pipelined
    (the agent keeps training with the current reward model while people label; the reward model is updated as
    soon as a session's last label arrives). Scripted teachers answer at once, so both loops are the same for
    them. Studies choose pipelined by default."""
    max_steps_ahead: int | None = None
    """pipelined: env steps the agent may run past the step at which a still unanswered session was asked before
    it waits for the labels (default: --feedback-every, one session interval)."""
    stop_at_budget: bool = False
    """End the run once the feedback budget is spent and learned from (human studies)."""
    lambda_aux: float = 20.0
    """Weight in Eq. 8 of the auxiliary term of rdynamics, l2embedding and bisim (the paper gives none: 20 as
    --lambda-ad). They draw from the --ad-window most recent episodes, --ad-batch samples per member and step."""
    bisim_gamma: float = 0.99
    """bisim: discount gamma of the predicted next-embedding distance in Eq. 11."""
    surf_mu: int = 4
    """surf: unlabelled pairs per labelled pair of a reward-model minibatch (mu, Table 4)."""
    surf_tau: float = 0.95
    """surf: confidence a pseudo-label needs to be kept (tau, Table 4)."""
    surf_lambda: float = 1.0
    """surf: weight of the pseudo-labelled cross-entropy (lambda, Table 4)."""
    surf_crop: bool = False
    """surf: temporal crop of the unlabelled pairs (stored 2 x 5 steps longer, cropped to segment length +-5);
    off as in the paper."""
    surf_reward_update: int = 20
    """surf: reward-model epochs per feedback session, all of them (SURF's own schedule, reward_update 20 on
    Meta-World: no early stop at --reward-epochs' 97% accuracy)."""
    surf_pool_size: int = 5000
    """surf: most unlabelled pairs kept across sessions; each session adds --unlabelled-ratio x its queries and the
    oldest go first."""
    unlabelled_ratio: int = 10
    """surf, tloss: unlabelled pairs (surf) or segments (tloss) drawn each session per query of the session."""
    tloss_margin: float = 1.0
    """tloss: margin m of the triplet loss (Eq. 13)."""
    tloss_batch: int = 16
    """tloss: labelled pairs forming the good/bad sets, and unlabelled anchors, per member and step: 8, 16 or 32."""
    tloss_lambda: float = 1.0
    """tloss, adloss-tloss: weight of the triplet loss in Eq. 8."""


FAMILY_DEFAULTS: dict[str, dict[str, Any]] = {
    "metaworld": dict(
        feedback_budget=2000,
        queries_per_session=25,
        feedback_every=5000,
        hidden=256,
        depth=3,
        batch_size=512,
        lr=3e-4,
    ),
    "dmc": dict(
        feedback_budget=1000,
        queries_per_session=100,
        feedback_every=30000,
        hidden=1024,
        depth=2,
        batch_size=1024,
        lr=1e-4,
    ),
}


def resolve(cfg: TrainConfig) -> TrainConfig:
    """Fill unset fields with the family's paper defaults and check every value; raises ValueError."""
    fam = parse_env_id(cfg.env).family
    values = asdict(cfg)
    for k, v in FAMILY_DEFAULTS[fam].items():
        if values[k] is None:
            values[k] = v
    if values["max_steps_ahead"] is None:
        values["max_steps_ahead"] = values["feedback_every"]
    if values["out"] is None:
        values["out"] = f"runs/{cfg.algo}-{cfg.env.replace('/', '-')}-s{cfg.seed}"
    c = TrainConfig(**values)
    problems = []
    if c.algo not in ALGOS:
        problems.append(f"--algo must be one of {', '.join(ALGOS)}, got {c.algo!r}")
    if c.teacher.startswith(FITTED_PREFIX):
        try:  # recorded as fitted:<absolute path>#<participant>: a resume from elsewhere finds the same file
            c.teacher = load_fitted_teacher(c.teacher).spec
        except ValueError as e:
            problems.append(f"--teacher: {e}")
    elif c.teacher not in PRESETS:
        problems.append(
            f"--teacher must be one of {', '.join(PRESETS)} or fitted:FILE[#participant], got {c.teacher!r}"
        )
    if c.sampling not in SAMPLINGS:
        problems.append(f"--sampling must be one of {', '.join(SAMPLINGS)}, got {c.sampling!r}")
    if c.loop not in LOOPS:
        problems.append(f"--loop must be one of {', '.join(LOOPS)}, got {c.loop!r}")
    if c.device not in DEVICES:
        problems.append(f"--device must be one of {', '.join(DEVICES)}, got {c.device!r}")
    elif c.device == "cuda" and not torch.cuda.is_available():
        problems.append("--device cuda: no CUDA device is available here (torch.cuda.is_available() is False)")
    if c.max_steps_ahead is not None and c.max_steps_ahead < 0:
        problems.append(f"--max-steps-ahead must be >= 0, got {c.max_steps_ahead}")
    if c.algo != "sac" and c.feedback_budget == 0:
        problems.append(
            "--feedback-budget 0 with a preference algorithm would never ask for a label (and train on the "
            "pre-training reward forever): give a budget, or use --algo sac for the true reward"
        )
    if c.sac_init not in SAC_INITS:
        problems.append(f"--sac-init must be one of {', '.join(SAC_INITS)}, got {c.sac_init!r}")
    if c.precision not in ("float32", "bfloat16"):
        problems.append(f"--precision must be float32 or bfloat16, got {c.precision!r}")
    if c.ad_target not in ("raw", "normalized"):
        problems.append(f"--ad-target must be raw or normalized, got {c.ad_target!r}")
    for name in (
        "steps",
        "queries_per_session",
        "feedback_every",
        "eval_every",
        "eval_episodes",
        "segment_length",
        "reward_epochs",
        "reward_batch",
        "ensemble",
        "ad_window",
        "ad_batch",
        "query_window",
        "checkpoint_every",
        "hidden",
        "depth",
        "batch_size",
        "knn_k",
    ):
        if getattr(c, name) <= 0:
            problems.append(f"--{name.replace('_', '-')} must be positive, got {getattr(c, name)}")
    for name in ("feedback_budget", "seed_steps", "pretrain_steps", "reset_updates", "threads"):
        if getattr(c, name) < 0:
            problems.append(f"--{name.replace('_', '-')} must be >= 0, got {getattr(c, name)}")
    if c.algo != "sac" and c.seed_steps + c.pretrain_steps >= c.steps:
        problems.append(
            f"--seed-steps + --pretrain-steps ({c.seed_steps + c.pretrain_steps}) leave no steps for preference "
            f"learning within --steps {c.steps}"
        )
    if c.metaworld_obs not in METAWORLD_OBS_MODES:
        problems.append(f"--metaworld-obs must be one of {', '.join(METAWORLD_OBS_MODES)}, got {c.metaworld_obs!r}")
    for name in ("surf_mu", "unlabelled_ratio", "surf_reward_update", "surf_pool_size"):
        if getattr(c, name) <= 0:
            problems.append(f"--{name.replace('_', '-')} must be positive, got {getattr(c, name)}")
    for name in ("lambda_aux", "surf_lambda", "tloss_lambda", "tloss_margin"):
        if not getattr(c, name) >= 0:
            problems.append(f"--{name.replace('_', '-')} must be >= 0, got {getattr(c, name)}")
    for name in ("surf_tau", "bisim_gamma"):
        if not 0 <= getattr(c, name) <= 1:
            problems.append(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(c, name)}")
    if c.tloss_batch not in (8, 16, 32):
        problems.append(f"--tloss-batch must be 8, 16 or 32 (Appendix G), got {c.tloss_batch}")
    if c.surf_crop and c.algo != "surf":
        problems.append(f"--surf-crop applies only to --algo surf, got --algo {c.algo}")
    if c.surf_crop and c.segment_length <= SURF_CROP:
        problems.append(f"--surf-crop needs --segment-length > {SURF_CROP}, got {c.segment_length}")
    if problems:
        raise ValueError("; ".join(problems))
    return c


def torch_device(name: str) -> torch.device:
    """The torch device of ``--device`` (resolved: auto is cuda when available)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
