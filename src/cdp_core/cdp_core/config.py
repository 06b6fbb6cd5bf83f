"""Every parameter of the stack, with its one default and description: the config
dataclasses the nodes declare their ROS parameters from (cdp_bridge.nodeutil.declare_config)
and cdp_core.stack composes into one run. Plain dataclasses, no ROS, torch, sklearn or
gymnasium at import, so that a run's config is checked in a fraction of a second.

SharedConfig holds the values every node of a run must agree on: each is a field there and
nowhere else. A run's config sets them once, in its `/**` section; every node declares them
from SharedConfig (cdp_bridge.nodeutil.declare_config) and the core classes that need one take
the SharedConfig as an argument.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .bag import SPLIT_BYTES
from .her import MAX_N_STEP, HerSettings


YAML_FORM = "yaml_form"
"""Field metadata key: how a run's config may write a string field other than as a string
(cdp_core.stack): "list", a YAML list of strings, joined by commas; "json", a YAML mapping,
written as JSON."""


def yaml_form(form: str) -> dict:
    return {YAML_FORM: form}


def require(config, **minimum) -> None:
    """Raise ValueError naming the first field of `config` below its minimum."""
    for name, low in minimum.items():
        value = getattr(config, name)
        if value < low:
            raise ValueError(f"{name} must be >= {low}, not {value}")


def bag_paths(preload: str) -> list[str]:
    """The folders of a `preload` value, in order."""
    return [p.strip() for p in preload.split(",") if p.strip()]


@dataclass
class SharedConfig:
    """Task and HER settings shared by the env nodes, the replay node and the learner."""

    env_id: str = "FetchReach-v4"
    """Id of the run's task: the gymnasium goal env the env nodes make (any registered one:
    the paper's Fetch*-v4 and HandManipulate*-v1, HandReach-v3, the mazes...) or a robot
    driver's own task name. The replay node and the learner serve only a TaskSpec announced
    under this id."""
    seed: int = 0
    """The run's seed: the learner's networks and the replay sampler use it as is, env node i
    seed + 1000 (i + 1) (cdp_core.stack.env_seed)."""
    replay_strategy: str = field(default="future", metadata=yaml_form("list"))
    """HER goal relabelling (cdp_core.her.GOAL_SOURCES): future, final or episode (each
    relabelling a replay_k / (replay_k + 1) share of the transitions of their own episode),
    none (plain DDPG), or a mix in stated shares, exact in every batch, e.g.
    'future=0.4,actual=0.4,real=0.2,warmup=25000' (a YAML list of the items is taken too):
    actual draws a desired goal, achieved an achieved goal, of any stored episode uniformly
    (CDP's priorities still choose the transitions; the goal only is foreign); real keeps the
    transition's own goal and is what the others leave; warmup: env steps stored before the
    mix applies, until then every relabelled share is future's. Rewards are recomputed for
    every goal. The replay node's batches and the learner's normalizer statistics both use
    it; SampleBatch carries it, and a replay node with another refuses the learner's
    requests. Costs nothing measurable: a few numpy gathers per batch."""
    replay_k: int = 4
    """HER ratio: relabelled transitions per original one (future, final, episode; a mix
    states its shares instead). The replay node's batches and the learner's normalizer
    statistics both use it."""

    outlier_threshold: float = 6.0
    """Source health (cdp_core.source_health): an episode whose observation or goal episode
    means lie more than this many robust spreads (1.4826 MAD + 5% of the plausible bound)
    from the median of the last 200 episodes of all sources is an outlier, not trained on;
    a source with 3 outliers in its last 20 episodes is held apart until 20 in a row are
    inliers. The replay node and the learner screen alike. 0: no screening."""

    preload: str = field(default="", metadata=yaml_form("list"))
    """Comma-separated rosbag2 folders (a recording of an earlier run: `--record`; or
    `python -m cdp_tools.bag import` of arrays from elsewhere) whose Episodes start the run:
    the replay node stores them and the learner's normalizers take their statistics, each
    admitted by the rules of live episodes (task, dimensions, bounds, duplicates) but needing
    no sender proof, since the user chose them. Taken once: a resumed run has them already."""

    def __post_init__(self) -> None:
        HerSettings.of(self)  # raises with the reason
        if not self.outlier_threshold >= 0:
            raise ValueError(f"outlier_threshold must be >= 0 (0: off), not "
                             f"{self.outlier_threshold}")


ENV_NODE_SHARED = ("env_id",)
"""The shared values an env node declares (it has a seed of its own, EnvNodeConfig.seed, and
no part in HER, preloads or screening); the replay node and the learner declare them all."""


def shared_names(section: str) -> tuple[str, ...]:
    """The SharedConfig fields a node section (env_node, replay_node, learner_node) declares."""
    from dataclasses import fields

    return ENV_NODE_SHARED if section == "env_node" else tuple(
        f.name for f in fields(SharedConfig))


def shared_skip(section: str) -> tuple[str, ...]:
    """The SharedConfig fields that section does not declare (declare_config's skip)."""
    from dataclasses import fields

    return tuple(f.name for f in fields(SharedConfig) if f.name not in shared_names(section))


@dataclass
class DensityConfig:
    """Settings of the V-GMM density model (defaults: the paper's / sklearn's).

    Attributes:
        n_components: Upper bound on mixture components K; the Dirichlet prior switches
            unneeded ones off (paper: 3).
        weight_concentration_prior_type: 'dirichlet_distribution' (paper) or
            'dirichlet_process'.
        covariance_type: 'full', 'tied', 'diag' or 'spherical'. 'full' is the paper's;
            'diag' is far cheaper at 707 dimensions if fit time matters.
        max_iter: Maximum EM (variational) iterations per fit (sklearn default 100).
        tol: Convergence threshold on the lower-bound change.
        reg_covar: Added to covariance diagonals; keeps near-deterministic steps (a block
            that never moves) from making covariances singular.
        n_init: Independent initialisations; the best lower bound is kept.
        init_params: 'kmeans', 'k-means++', 'random' or 'random_from_data'.
        random_state: Seed of the mixture's initialisation and of subsampling.
        max_fit_samples: 0 fits on every trajectory given (the paper's setting). > 0 fits
            on a uniform random subsample of at most that many trajectories: fit cost is
            roughly linear in N, so this bounds Hand (707-dim) fit time; densities are
            still scored for every trajectory.
        component_weight_threshold: A component counts as effective in FitReport when its
            mixing weight exceeds this.
    """

    n_components: int = 3
    weight_concentration_prior_type: str = "dirichlet_distribution"
    covariance_type: str = "full"
    max_iter: int = 100
    tol: float = 1e-3
    reg_covar: float = 1e-6
    n_init: int = 1
    init_params: str = "kmeans"
    random_state: int = 0
    max_fit_samples: int = 0
    component_weight_threshold: float = 1e-2

    def __post_init__(self) -> None:
        if self.n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {self.n_components}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        if self.max_fit_samples < 0:
            raise ValueError(f"max_fit_samples must be >= 0, got {self.max_fit_samples}")
        if self.max_fit_samples and self.max_fit_samples < self.n_components:
            raise ValueError(
                f"max_fit_samples ({self.max_fit_samples}) must be 0 or >= n_components "
                f"({self.n_components})"
            )



@dataclass
class TaskConfig:
    """How an env node makes its task and states its TaskSpec (parameters task.*). The paper's
    tasks need none of these; another goal env may need its success rule and bounds."""

    env_kwargs: str = field(default="", metadata=yaml_form("json"))
    """Keyword arguments for gym.make, as a JSON object, e.g. '{"continuing_task": true}' (in
    a run's config or --set, a YAML mapping is taken too)."""
    success_rule: str = ""
    """'distance' (success when |achieved - desired goal| <= distance_threshold) or 'hand'
    (the Shadow-Hand manipulation rule, its thresholds read from the env). Empty: what the env
    exposes (its distance_threshold or Hand thresholds), else a known task's (the mazes)."""
    distance_threshold: float = 0.0
    """The goal distance of the 'distance' rule (0: the env's own)."""
    max_abs_observation: float = 0.0
    """Plausible |observation| bound (0: the paper's tasks' stated one, else none)."""
    max_abs_goal: float = 0.0
    """Plausible |goal| bound (0: the paper's tasks' stated one, else none)."""

    def __post_init__(self) -> None:
        self.kwargs  # raises with the reason
        if self.success_rule not in ("", "distance", "hand"):
            raise ValueError(f"success_rule must be distance or hand, not {self.success_rule!r}")
        for name in ("distance_threshold", "max_abs_observation", "max_abs_goal"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, not {getattr(self, name)}")

    @property
    def kwargs(self) -> dict:
        import json

        if not self.env_kwargs.strip():
            return {}
        try:
            value = json.loads(self.env_kwargs)
        except json.JSONDecodeError as err:
            raise ValueError(f"env_kwargs is not JSON ({err}): {self.env_kwargs!r}") from None
        if not isinstance(value, dict):
            raise ValueError(f"env_kwargs must be a JSON object, not {self.env_kwargs!r}")
        return value

    def task_of(self, env, env_id: str):
        """The TaskSpec of an env made with these kwargs (cdp_core.envs.task_of)."""
        from .envs import task_of

        return task_of(env, env_id, self.success_rule, self.distance_threshold,
                       self.max_abs_observation, self.max_abs_goal)


@dataclass
class EnvNodeConfig:
    """An env node's parameters."""

    n_envs: int = 2
    """Environments stepped in lockstep; episodes per batch."""
    seed: int = 0
    """This node's own seed, not the run's: its envs' (env i gets seed + i) and its noise.
    A run derives env node i's from the run's seed (cdp_core.stack.env_seed: seed + 1000
    (i + 1))."""
    noise_eps: float = 0.2
    """Std of Gaussian exploration noise, as a fraction of max action."""
    random_eps: float = 0.3
    """Probability of a uniformly random action per step."""
    initial_random_steps: int = 0
    """This node's first exploring episodes, until they hold this many env steps (all its
    envs together, counted from its start), act uniformly at random whatever the policy
    (mrl's 10k initial random steps: 10000 / the run's workers on each node). 0: the policy
    from its first publication on."""
    task: TaskConfig = field(default_factory=TaskConfig)
    """How the task is made and announced (parameters task.*)."""
    indexed_lookups: bool = True
    """Resolve the task's joint and site names once instead of at every step (the same
    observations, about 30% less CPU a step; cdp_core.envs.IndexedMujocoUtils). False:
    gymnasium-robotics' own look-ups, kept as the stack bench's baseline."""
    test_rollouts: int = 10
    """Deterministic test episodes run when a policy asks for a test."""
    max_policy_lag: int = 1
    """Batches this node may run ahead of the newest policy version (-1: no limit)."""
    confirm_timeout_s: float = 120.0
    """A started node acts with a policy only once the learner has confirmed its current one
    (a signed challenge on `current_policy`). When the learner's service is there but has
    not answered for this long, the node stops with the reason, and the run script restarts
    it with a fresh DDS participant (a restarted node's discovery can go wrong on a loaded
    host). 0: ask for ever."""
    max_batches: int = 0
    """Stop after this many batches of n_envs episodes (0: never)."""
    episode_subscribers: list[str] = field(
        default_factory=lambda: ["replay_node", "learner_node"])
    """Episodes are published only once these nodes subscribe to the episodes topic, so that
    none is lost to a late starter (other subscribers, e.g. `ros2 topic echo`, do not count)."""
    resend_batches: int = 4
    """Batches of episodes kept after publishing and published again when `resend_to` has a
    new subscription (it was restarted) or one back (after a link cut longer than the DDS
    lease): what it missed meanwhile arrives, and what it already holds is refused as a
    duplicate. At most max_policy_lag + 1 batches go out while no policy comes, so the
    default covers a lag of up to 3. 0: never resend."""
    resend_to: str = "replay_node"
    """The node whose new or returning subscription triggers a resend: the one that stores
    episodes. Not the learner: a restarted learner resumes from its checkpoint and counts
    only the episodes that come after it."""

    def __post_init__(self) -> None:
        if isinstance(self.task, dict):  # from a flat parameter group (task.*)
            self.task = TaskConfig(**self.task)
        if self.n_envs < 1 or self.test_rollouts < 0 or self.max_batches < 0:
            raise ValueError(f"n_envs must be >= 1 and test_rollouts, max_batches >= 0, not "
                             f"{self.n_envs}, {self.test_rollouts}, {self.max_batches}")
        require(self, confirm_timeout_s=0.0)
        require(self, initial_random_steps=0)
        if self.max_policy_lag < -1 or self.resend_batches < 0:
            raise ValueError("max_policy_lag must be >= -1 and resend_batches >= 0")
        if not (self.noise_eps >= 0 and 0.0 <= self.random_eps <= 1.0):
            raise ValueError(f"noise_eps must be >= 0 and random_eps in [0, 1], not "
                             f"{self.noise_eps}, {self.random_eps}")



TEST_SEED_OFFSET = 1_000_003
"""An env node's test worker is seeded its node's seed + this: test episodes never repeat
training episodes' starts."""



BUILTIN_REPLAY_METHODS = ("uniform", "cdp", "per")
"""The samplers cdp_core.replay ships (its SAMPLERS may hold more, registered beside them)."""

METHOD_SETTINGS_PREFIX = "method."
"""The replay node's parameters of a replay method's own settings: method.<field>
(cdp_core.samplers)."""


@dataclass
class ReplayConfig:
    """Replay settings; defaults are those of the paper's code base (baselines her)."""

    replay_method: str = "uniform"
    """Which trajectories are replayed: uniform (DDPG+HER), cdp (+ Curiosity-Driven
    Prioritization) or per (+ PER)."""
    capacity_transitions: int = 1_000_000
    """Buffer capacity in transitions (whole episodes kept)."""
    max_batch_size: int = 65_536
    """Largest SampleBatch request served; larger ones are refused."""
    density: DensityConfig = field(default_factory=DensityConfig)
    """CDP: the V-GMM settings (parameters density.*)."""
    rank_exponent: float = 1.0
    """CDP: p proportional to rank^exponent (1: the paper; 1/temperature in the authors'
    later code)."""
    refit_niceness: int = 0
    """CDP: the refit runs on a thread of its own at this Linux nice value (0-19 above the
    node's): on a machine whose cores training keeps busy, a higher value gives the fit only
    the time training leaves, so it delays the new priorities instead of the epoch."""
    per_alpha: float = 0.6
    """PER (Schaul et al. 2016, proportional): priority (|TD| + eps)^alpha."""
    per_beta0: float = 0.4
    """PER: importance-weight exponent at the start, annealed to 1."""
    per_beta_steps: int = 100_000
    """PER: sampled batches over which beta anneals to 1."""
    per_eps: float = 1e-6
    """PER: added to |TD|."""
    per_max_td: float = 0.0
    """PER: larger |TD| is clipped to this before it becomes a priority (0: the task's
    horizon T, the widest TD possible when rewards lie in [-1, 0] and returns in
    [-1/(1-gamma), 0] with the default gamma 1 - 1/T), so that one absurd TD cannot pin
    PER's maximum priority, which every new transition inherits, far above all others."""

    def __post_init__(self) -> None:
        if isinstance(self.density, dict):  # from a flat parameter group (density.*)
            self.density = DensityConfig(**self.density)
        if self.capacity_transitions < 1 or self.max_batch_size < 1 or self.per_beta_steps < 1:
            raise ValueError("capacity_transitions, max_batch_size and per_beta_steps must be "
                             f">= 1, not {self.capacity_transitions}, {self.max_batch_size}, "
                             f"{self.per_beta_steps}")
        if not (0.0 <= self.per_alpha and 0.0 <= self.per_beta0 <= 1.0 and self.per_eps > 0
                and self.per_max_td >= 0 and self.rank_exponent >= 0
                and 0 <= self.refit_niceness <= 19):
            raise ValueError("PER/CDP settings out of range: per_alpha >= 0, 0 <= per_beta0 <= 1, "
                             "per_eps > 0, per_max_td >= 0, rank_exponent >= 0, "
                             "0 <= refit_niceness <= 19")



@dataclass
class ReplayNodeConfig:
    """The replay node's own parameters (the replay's are ReplayConfig's, the run's shared
    ones SharedConfig's)."""

    stats_period_s: float = 5.0
    """Period of ReplayStats messages."""
    checkpoint_path: str = ""
    """Save the stored episodes and sampler state here (.npz) at every RefitDensity call,
    i.e. each epoch end; empty: never (the run script sets run_dir/checkpoints)."""
    resume: bool = False
    """Start from checkpoint_path's episodes (a resumed run) if it exists."""
    max_epoch: int = -1
    """The run's last epoch (the learner's n_epochs - 1, derived by cdp_core.stack): a
    RefitDensity request for a later or negative epoch is refused. -1: no upper bound."""
    record_path: str = ""
    """Record every accepted episode, in the order accepted, to this rosbag2 folder (MCAP,
    zstd chunks; cdp_core.bag). A restarted node records on into the next free
    `<record_path>_<k>`. Empty: no recording (scripts/run.sh --record sets RUN_DIR/bag)."""
    record_split_mb: int = SPLIT_BYTES >> 20
    """Start a new .mcap file of the bag once the current one holds this many MB."""
    request_window_s: float = 60.0
    """A service request is taken only within this many seconds of being made (its sent_ns)
    and once (its nonce): a recorded request sent again is refused."""
    max_clock_skew_s: float = 1.0
    """How far the learner's host clock may differ from this node's: a request made before
    this node started (by more than this) is a recorded one (cdp_core.freshness)."""

    def __post_init__(self) -> None:
        if not self.stats_period_s > 0:
            raise ValueError(f"stats_period_s must be > 0, not {self.stats_period_s}")
        if not self.request_window_s > 0 or not self.max_clock_skew_s >= 0:
            raise ValueError("request_window_s must be > 0 and max_clock_skew_s >= 0, not "
                             f"{self.request_window_s}, {self.max_clock_skew_s}")
        if self.record_split_mb < 1:
            raise ValueError(f"record_split_mb must be >= 1, not {self.record_split_mb}")



@dataclass
class TrainerConfig:
    """The learner's loop. With W env nodes of n_envs each, episodes_per_cycle = W x n_envs
    (the run script derives it)."""

    n_epochs: int = 50
    """Epochs to train (a resumed run counts the epochs already done)."""
    n_cycles: int = 50
    """Training cycles per epoch."""
    n_batches: int = 40
    """Updates per cycle (when updates_per_step is 0)."""
    updates_per_step: float = 0.0
    """The update-to-data ratio: gradient updates per environment step taken in. > 0: after
    each cycle's episodes the learner has made exactly floor(updates_per_step x env steps)
    updates in all (n_batches is then not used), whatever the machine's speed and across
    resumes. 0: n_batches per cycle, baselines' way."""
    batch_size: int = 256
    """Transitions per update; scale it with the number of workers (baselines: 256 per MPI
    worker)."""
    target_update_interval: int = 0
    """Updates between target-network updates (polyak averaging, AgentConfig.polyak the
    share kept): 0 once per cycle, after its updates (baselines'); N the targets moved every
    N updates (1: after every update, SAC's way, with polyak near 1; mrl's FetchPush recipe:
    10 with polyak 0.95). td3 counts only its delayed actor updates, so 1 moves its targets
    with each actor step, as TD3 does. Each move is one pass over the networks' parameters,
    small beside an update."""
    episodes_per_cycle: int = 2
    """New episodes each cycle waits for: (env nodes) x (n_envs each)."""
    test_episodes: int = 10
    """Test episodes (summed over env nodes) behind each epoch's test success."""
    stop_success: float = -1.0
    """Stop after an epoch whose test success reaches this (-1: off)."""
    run_dir: str = "runs/latest"
    """Folder for the CSV, TensorBoard events and checkpoints."""
    resume: bool = False
    """Continue from run_dir/checkpoints/latest.pt."""
    tensorboard: bool = True
    """Also write each epoch's figures as TensorBoard events in run_dir/tensorboard."""
    torch_threads: int = 1
    """Threads of torch's CPU ops."""

    def __post_init__(self) -> None:
        require(self, n_epochs=1, n_cycles=1, n_batches=0, batch_size=1, episodes_per_cycle=1,
                test_episodes=0, torch_threads=1, updates_per_step=0.0, target_update_interval=0)
        if not (self.stop_success == -1.0 or 0.0 <= self.stop_success <= 1.0):
            raise ValueError(f"stop_success must be -1 (off) or in [0, 1], not {self.stop_success}")



@dataclass
class LearnerNodeConfig:
    """The learner node's own parameters (the training loop's are TrainerConfig's, the
    networks' AgentConfig's, the run's shared ones SharedConfig's)."""

    test_timeout_s: float = 120.0
    """Longest wait for test results at an epoch end."""
    test_ask_again_s: float = 15.0
    """Wait for test results this long before asking again (a new publication of the tested
    policy): a request can be lost on the way, for instance pushed out of an env node's queue
    by a flood of recorded policies. An env node that answered already sends its result
    again; the learner counts one per env node. 0: ask once."""
    service_timeout_s: float = 15.0
    """Longest wait for a SampleBatch answer (normally milliseconds) before asking again: a
    replay node that died and restarted answers only new requests."""
    lost_episode_wait_s: float = 20.0
    """When no episode has arrived for this long and every env node reports (on
    /diagnostics) that it holds the newest policy and waits for a newer one, the episodes
    still missing for the cycle were lost in transit: they are written off (logged, counted
    in the learner's diagnostics) and training goes on. 0: wait for ever."""
    final_write_wait_s: float = 300.0
    """At the run's end, how long the learner keeps trying to write what a full disk held
    back (its checkpoints, CSV rows) before it stops with the reason (exit status 74)."""

    def __post_init__(self) -> None:
        require(self, test_timeout_s=0.0, test_ask_again_s=0.0, service_timeout_s=0.1,
                lost_episode_wait_s=0.0, final_write_wait_s=0.0)



LEARNER_ALGORITHMS = ("ddpg", "td3", "sac")
"""The learners cdp_core.agent implements."""

ACTIVATIONS = ("relu", "gelu", "elu", "silu", "tanh")
"""Hidden-layer activations of actor and critic; gelu is its tanh approximation, which the
numpy actor of the env nodes computes exactly as torch does."""


@dataclass
class AgentConfig:
    """The learner's algorithm, networks and hyperparameters. Defaults: baselines' DDPG+HER,
    the CDP paper's learner; config/learners/ holds the modern recipes."""

    algorithm: str = "ddpg"
    """ddpg (baselines' HER learner: one critic, actor and critic gradients taken at the same
    parameters), td3 (twin critics, the smaller of their targets, target policy smoothing,
    delayed actor updates) or sac (twin critics, a tanh-Gaussian actor, a learned entropy
    temperature). Every replay method works with each; PER's |TD| is the first critic's."""
    hidden_size: int = 256
    """Units per hidden layer, actor and critic."""
    hidden_layers: int = 3
    """Number of hidden layers, actor and critic."""
    layer_norm: bool = False
    """LayerNorm (eps 1e-5, learned scale and shift) after each hidden Linear, before the
    activation, in actor and critic: it keeps high update-to-data ratios stable."""
    activation: str = "relu"
    """Hidden activation of actor and critic: relu, gelu (tanh approximation), elu, silu, tanh."""
    target_noise: float = 0.2
    """td3: std of the Gaussian noise added to the target policy's action (target policy
    smoothing), as a fraction of max_action."""
    target_noise_clip: float = 0.5
    """td3: that noise is clipped to +-this fraction of max_action."""
    policy_delay: int = 2
    """td3: the actor is updated once per this many critic updates."""
    initial_temperature: float = 0.1
    """sac: the entropy temperature alpha at the start (it is learned)."""
    target_entropy_per_dim: float = -1.0
    """sac: the entropy target, per action dimension (-1: SAC's usual -action_dim)."""
    temperature_lr: float = 1e-3
    """sac: Adam learning rate of log alpha."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    polyak: float = 0.95
    """Target averaging: target <- polyak * target + (1 - polyak) * main."""
    gamma: float = -1.0
    """Discount; negative means 1 - 1/T with T the task's horizon (0.98 for Fetch's T=50)."""
    action_l2: float = 1.0
    """Weight of the mean squared (action / max_action) penalty in the actor loss."""
    clip_obs: float = 5.0
    """Normalized observations and goals are clipped to +-clip_obs."""
    norm_eps: float = 0.01
    """Lower bound on the normalizers' std."""
    norm_trim_episodes: int = 5
    """Episodes per dimension and side left out of the normalizers' statistics (the most
    extreme episode means and variances): any this many episodes, whatever in-bound values
    they carry, cannot move the normalizers beyond the genuine episodes' range
    (cdp_core.normalizer). 0 gives HER's plain running statistics."""
    max_action: float = 1.0
    """Actions lie in [-max_action, max_action]."""
    clip_return: bool = True
    """Clip critic targets to [-1/(1-gamma), 0], the range of returns for rewards in [-1, 0]."""
    n_step: int = 1
    """Steps of the relabelled returns in the critic's target: 1 is the one-step target
    (baselines'); n > 1 is MHER(lambda) (arXiv 2102.12962): the 1..n-step returns under the
    relabelled goal, each bootstrapped from the target networks and cut at the episode's
    end, averaged with weights n_step_lambda^(i-1). Batches then carry each transition's
    next n - 1 steps (SampleBatch n_step)."""
    n_step_lambda: float = 0.7
    """MHER(lambda)'s weight decay over the i-step returns (the paper's 0.7 for Fetch):
    towards 0 the one-step target, 1 their plain mean."""
    device: str = "cpu"
    """Where the networks and optimizers live: cpu, cuda (or cuda:N), or auto (cuda when one
    is available, else cpu, with a log line). Normalizers stay on the host; each batch goes
    to the device in one copy from pinned memory, the policy comes back to the host."""

    def __post_init__(self) -> None:
        if self.algorithm not in LEARNER_ALGORITHMS:
            raise ValueError(f"algorithm must be one of {', '.join(LEARNER_ALGORITHMS)}, not "
                             f"{self.algorithm!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, not "
                             f"{self.activation!r}")
        if not (self.target_noise >= 0 and self.target_noise_clip >= 0 and self.policy_delay >= 1
                and self.initial_temperature > 0 and self.temperature_lr > 0):
            raise ValueError("need target_noise, target_noise_clip >= 0, policy_delay >= 1 and "
                             "initial_temperature, temperature_lr > 0")
        if self.hidden_size < 1 or self.hidden_layers < 1:
            raise ValueError(f"hidden_size and hidden_layers must be >= 1, not "
                             f"{self.hidden_size}, {self.hidden_layers}")
        if not (self.actor_lr > 0 and self.critic_lr > 0):
            raise ValueError(f"actor_lr and critic_lr must be > 0, not {self.actor_lr}, "
                             f"{self.critic_lr}")
        if not 0.0 <= self.polyak <= 1.0:
            raise ValueError(f"polyak must be in [0, 1], not {self.polyak}")
        if not (self.gamma < 0 or 0.0 <= self.gamma < 1.0):
            raise ValueError(f"gamma must be in [0, 1), or negative for 1 - 1/T, not {self.gamma}")
        if not (self.action_l2 >= 0 and self.clip_obs > 0 and self.norm_eps > 0
                and self.max_action > 0):
            raise ValueError("action_l2 must be >= 0 and clip_obs, norm_eps, max_action > 0")
        if self.norm_trim_episodes < 0:
            raise ValueError(f"norm_trim_episodes must be >= 0, not {self.norm_trim_episodes}")
        if not 1 <= self.n_step <= MAX_N_STEP or not 0.0 < self.n_step_lambda <= 1.0:
            raise ValueError(f"n_step must be in 1..{MAX_N_STEP} and n_step_lambda in (0, 1], "
                             f"not {self.n_step}, {self.n_step_lambda}")


@dataclass
class RunIdentityConfig:
    """Which run a node belongs to and whom it trusts (cdp_core.auth). Every node declares
    these; cdp_core.stack derives them from the run folder and the worker layout."""

    run_key_file: str = ""
    """The run's secret key (RUN_DIR/run.key, written at the run's start, owner-only): every
    message between the run's nodes carries a tag made with it and is refused when the tag
    does not verify, and the node must run in the run's namespace (cdp_core.auth.namespace_of).
    Empty: nothing is signed or checked and any process on the domain can feed the node (a
    node started by hand for debugging; it warns at start)."""
    episode_senders: str = ""
    """Comma-separated names of the env nodes whose episodes the replay node and the learner
    take (the run's env_node_0..K-1); an episode naming another source is refused. Empty:
    any source."""

    def senders(self) -> frozenset[str] | None:
        names = frozenset(s.strip() for s in self.episode_senders.split(",") if s.strip())
        return names or None


@dataclass
class PolicyNodeConfig:
    """The policy node's parameters (cdp_policy_node): an exported policy served on a robot.
    Its topics and action are fixed names in its namespace (remap to rename): observation
    (GoalObservation in), command (PolicyCommand out), reach_goal (the ReachGoal action)."""

    policy_file: str = ""
    """The exported ONNX file to act with (cdp_learner_node export --onnx); configure loads
    it and checks it against the task it carries. Empty: follow a live run (follow_task)."""
    follow_task: str = ""
    """With no policy_file: follow the live run of this task in the node's namespace, acting
    with its newest signed policy (PolicyParams, a numpy forward pass as the env nodes do)
    on the task its env nodes announce; the run's run_key_file is then needed."""
    autostart: bool = False
    """Configure and activate at start (as a lifecycle manager would); false: wait for the
    change_state service."""
    answer_observations: bool = True
    """Answer every observation with a command for its own desired goal while no ReachGoal
    runs (per message); false: only a ReachGoal run commands."""
    control_rate_hz: float = 0.0
    """Act on at most this many observations a second (those in between get no command);
    0: on every observation."""
    max_observation_age_s: float = 0.5
    """An observation stamped longer ago than this on arrival (or this far in the future)
    gets the hold action; 0: stamps are not checked."""
    watchdog_s: float = 1.0
    """While active, no observation for this long: the hold action is sent once, a running
    ReachGoal ends ("observations stopped"); 0: no watchdog."""
    hold_action: list[float] = field(default_factory=lambda: [0.0])
    """The command sent instead of the policy's (one value: every action component; else
    action_dim values), within the task's action bound. Zeros hold a Fetch arm in place."""
    onnx_threads: int = 1
    """onnxruntime's threads for one forward pass (one: a control step's pass is
    microseconds, more threads only add jitter)."""
    observation_queue_depth: int = 4
    """Observations the subscription keeps while the node is busy (KEEP_LAST). Small: after
    a stall the newest observations are the ones worth acting on, and a deep queue would act
    on old ones; those pushed out are counted (dropped_observations on /diagnostics, from the
    gaps in the robot's sequence numbers)."""
    goal_timeout_s: float = 0.0
    """A ReachGoal running longer than this ends ("time limit"), whatever the robot sends;
    0: no time limit (max_steps, counting held steps, and the watchdog bound it)."""

    def __post_init__(self) -> None:
        require(self, control_rate_hz=0.0, max_observation_age_s=0.0, watchdog_s=0.0,
                onnx_threads=1, observation_queue_depth=1, goal_timeout_s=0.0)
        for name in ("control_rate_hz", "max_observation_age_s", "watchdog_s",
                     "goal_timeout_s"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number >= 0, not "
                                 f"{getattr(self, name)}")
        if not all(math.isfinite(v) for v in self.hold_action) or not self.hold_action:
            raise ValueError(f"hold_action must be one or action_dim finite numbers, not "
                             f"{list(self.hold_action)}")

    def hold_for(self, action_dim: int) -> list[float]:
        """hold_action at the task's action size."""
        values = [float(v) for v in self.hold_action]
        return values * action_dim if len(values) == 1 else values


@dataclass
class SimRobotConfig:
    """The simulated robot's parameters (cdp_env_node sim_robot): a gymnasium goal env behind
    the policy node's topics, observation out and command in, at the env's control rate."""

    env_id: str = "FetchReach-v4"
    """The goal env to run."""
    seed: int = 0
    """Episode i starts with env.reset(seed=seed + i)."""
    task: TaskConfig = field(default_factory=TaskConfig)
    """How the task is made (parameters task.*), as for an env node."""
    episodes: int = 0
    """Run this many episodes of the task's horizon, then exit; 0: never reset by itself
    (the reset service starts an episode) and run until stopped."""
    control_rate_hz: float = 0.0
    """Steps a second; 0: the env's own control rate (1 / its dt: 25 Hz for Fetch)."""
    realtime: bool = True
    """Keep to control_rate_hz; false: step as soon as the command for the last observation
    arrives (tests, benches)."""
    command_timeout_s: float = 0.0
    """How long a step waits for the command answering its observation before it applies the
    hold (zero) action, as a robot whose controller missed a cycle; 0: one control period."""

    def __post_init__(self) -> None:
        require(self, episodes=0, control_rate_hz=0.0, command_timeout_s=0.0)
