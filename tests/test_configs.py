"""Every hydra config group composes and validates; bad values fail before training, naming the field.

Composition only (hydra's compose API): nothing is trained here, each test takes a fraction of a second.
"""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from trainers.config import CONFIG_DIR, validate_config

GROUPS = {
    "mp": ["promp", "vmp", "prodmp"],
    "phase": ["linear", "relu", "sigmoid", "exp"],
    "dataset": ["lshape", "angle", "sine", "bendedline"],
    "logger": ["csv", "wandb", "none"],
    "preset": ["fast", "quality"],
    "experiment": ["table4_1_lshape", "table4_2_bendedline", "table4_3_angle", "table4_4_sine"],
}
#: thesis tables: dataset and the phase function compared against the linear phase
TABLES = {
    "table4_1_lshape": ("lshape", "relu"),
    "table4_2_bendedline": ("bendedline", "sigmoid"),
    "table4_3_angle": ("angle", "relu"),
    "table4_4_sine": ("sine", "exp"),
}


def _compose(*overrides, hydra=False):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        return compose("train", overrides=list(overrides), return_hydra_config=hydra)


def test_config_groups_hold_exactly_the_documented_options():
    for group, options in GROUPS.items():
        found = sorted(p.stem for p in (Path(CONFIG_DIR) / group).glob("*.yaml"))
        extra = ["lasa"] if group == "dataset" else []
        assert found == sorted(options + extra), group


@pytest.mark.parametrize(("group", "option"), [(g, o) for g, opts in GROUPS.items() for o in opts])
def test_every_group_option_composes_and_validates(group, option):
    cfg = _compose(f"{group}={option}")
    validate_config(cfg)
    if group in ("mp", "phase", "dataset"):
        assert cfg[group].name == option
    if group == "logger":
        assert cfg.logger.backend == option


def test_defaults_reproduce_table_a1():
    cfg = _compose()
    assert (cfg.mp.name, cfg.phase.name, cfg.dataset.name, cfg.logger.backend) == (
        "vmp",
        "relu",
        "angle",
        "csv",
    )
    assert cfg.optim.lr == 3e-4
    assert cfg.replay_buffer.size == 1_000_000
    assert cfg.collector.init_random_frames == 100
    assert cfg.optim.batch_size == 256
    assert cfg.loss.alpha_init == 1.0
    assert (cfg.loss.gamma, cfg.loss.tau, cfg.loss.target_entropy) == (0.99, 0.005, 0.25)
    assert cfg.optim.utd_ratio == 1.0
    assert cfg.loss.loss_function == "l2"
    assert cfg.loss.num_qvalue_nets == 2
    # the default budget is short (make train); the thesis's 500k steps live in the experiments
    assert cfg.collector.total_frames < 500_000


@pytest.mark.parametrize("name", sorted(TABLES))
def test_experiments_sweep_their_thesis_table(name):
    cfg = _compose(f"experiment={name}", hydra=True)
    dataset, phase = TABLES[name]
    assert cfg.dataset.name == dataset
    assert cfg.collector.total_frames == 500_000
    params = cfg.hydra.sweeper.params
    assert params.mp == "promp,vmp"
    assert params.phase == f"linear,{phase}"
    assert params.seed == "0,1,2"
    # each file starts by telling how to run it
    text = (Path(CONFIG_DIR) / "experiment" / f"{name}.yaml").read_text()
    assert f"python -m trainers.train -m experiment={name}" in "\n".join(text.splitlines()[:4])


def test_any_lasa_shape_is_reachable_by_name_and_the_name_is_mandatory():
    validate_config(_compose("dataset=lasa", "dataset.name=Snake"))
    with pytest.raises(Exception, match=r"dataset\.name"):
        validate_config(_compose("dataset=lasa"))


def test_cluster_launcher_composes_as_submitit_slurm():
    cfg = _compose("hydra/launcher=cluster", "experiment=table4_3_angle", hydra=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("submitit_launcher.SlurmLauncher")
    assert launcher.timeout_min > 0 and launcher.cpus_per_task >= 1


def test_run_directories_are_named_after_the_cell_and_resume_reuses_its_own():
    cfg = _compose("mp=promp", "phase=exp", "dataset=sine", "seed=3", hydra=True)
    assert OmegaConf.select(cfg, "hydra.run.dir").startswith("runs/sine/promp-exp/seed=3/")
    assert cfg.hydra.sweep.subdir == "dataset=sine,mp=promp,phase=exp,seed=3"  # a sweep cell's directory
    assert cfg.hydra.output_subdir == ".hydra"
    resumed = _compose("resume=runs/some/run", hydra=True)
    assert resumed.hydra.run.dir == "runs/some/run"
    assert resumed.hydra.output_subdir == ".hydra/resumed"  # hydra's record of the first launch survives


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        (["mp.name=dmp"], r"mp\.name"),
        (["phase.name=cubic"], r"phase\.name"),
        (["dataset.name=NoSuchShape"], r"dataset\.name"),
        (["collector.total_frames=-5"], r"collector\.total_frames"),
        (["collector.init_random_frames=-1"], r"collector\.init_random_frames"),
        (
            ["optim.batch_size=512", "replay_buffer.size=100"],
            r"optim\.batch_size \(512\) must be <= replay_buffer",
        ),
        (["optim.lr=0"], r"optim\.lr"),
        (["optim.utd_ratio=-1"], r"optim\.utd_ratio"),
        (["env.num_envs=0"], r"env\.num_envs"),
        (
            ["env.num_envs=3", "collector.frames_per_batch=4"],
            r"collector\.frames_per_batch .* multiple of env\.num_envs",
        ),
        (["collector.total_frames=1001", "env.num_envs=2"], r"collector\.total_frames .* multiple"),
        (["checkpoint.interval=1100"], r"checkpoint\.interval .* multiple of logger\.interval"),
        (["eval.interval=-1"], r"eval\.interval"),
        (["loss.gamma=1.5"], r"loss\.gamma"),
        (["loss.target_entropy=high"], r"loss\.target_entropy"),
        (["network.hidden_sizes=[]"], r"network\.hidden_sizes"),
        (["replay_buffer.storage=disk"], r"replay_buffer\.storage"),
        (["device=tpu"], r"device"),
        (["env.device=meta"], r"env\.device \('meta'\) must be cpu, cuda, cuda:N or auto"),
        (["seed=-1"], r"seed"),
        (["+env.overrides.k_nope=1"], r"env\.overrides: unknown ViaPointConfig field\(s\) \['k_nope'\]"),
        (["+env.overrides.k_col=-inf"], r"env\.overrides: k_col must be a finite number"),
        (["eval.test_episodes=0"], r"eval\.test_episodes"),
        (["eval.test_seed=-1"], r"eval\.test_seed"),
        (["planner.candidates=0"], r"planner\.candidates \(0\) must be an integer >= 1"),
        (["planner.elites=200"], r"planner\.elites \(200\) must be <= planner\.candidates \(128\)"),
        (["+planner.horizn=3"], r"unknown planner field\(s\) \['horizn'\]"),
        (["planner.init_std=true"], r"planner\.init_std \(True\) must be a positive number"),
        (
            ["planner.dt_starts=[true]"],
            r"planner\.dt_starts \(\[True\]\) must be a non-empty list of numbers",
        ),
        (["planner_data.ratio=1.5"], r"planner_data\.ratio"),
        (["planner_data.bc_weight=-1"], r"planner_data\.bc_weight"),
        (["+planner_data.bogus=1"], r"unknown planner_data field\(s\) \['bogus'\]"),
        (
            ["planner_data.pretrain_steps=5"],
            r"planner_data\.pretrain_steps \(5\) must be 0 unless planner_data\.scenes",
        ),
        (
            ["planner_data.scenes=2", "planner_data.pretrain_bc_weight=-1"],
            r"planner_data\.pretrain_bc_weight",
        ),
        (["loss.deactivate_vmap=sometimes"], r"loss\.deactivate_vmap \('sometimes'\) must be true or false"),
        (["loss.fused_critics=1"], r"loss\.fused_critics \(1\) must be true or false"),
        (["compile.recompute=2"], r"compile\.recompute \(2\) must be true or false"),
        (["compile.env=maybe"], r"compile\.env \('maybe'\) must be true or false"),
        (["compile.policy=0"], r"compile\.policy \(0\) must be true or false"),
        (["keep_freed_memory=yes"], r"keep_freed_memory \('yes'\) must be true or false"),
        (["threads=0"], r"threads \(0\) must be an integer >= 1, auto or null"),
        (["threads=many"], r"threads \('many'\) must be an integer >= 1, auto or null"),
        (
            ["collector.batch_runs=yes please"],
            r"collector\.batch_runs \('yes please'\) must be true or false",
        ),
        (
            ["network.matmul_dtype=float16"],
            r"network\.matmul_dtype \('float16'\) must be one of float32, bfloat16, auto",
        ),
        # a string or an infinity where a number belongs: named, not a bare TypeError or a crash at step one
        (["optim.lr=fast"], r"optim\.lr \('fast'\) must be a finite number"),
        (["loss.gamma=abc"], r"loss\.gamma \('abc'\) must be a finite number"),
        (["optim.utd_ratio=inf"], r"optim\.utd_ratio \(inf\) must be a finite number"),
        (["loss.tau=0"], r"loss\.tau \(0\) must be in \(0, 1\]"),
        (["loss.target_entropy=true"], r"loss\.target_entropy \(True\) must be a finite number or"),
        (["checkpoint.replay_buffer=no"], r"checkpoint\.replay_buffer \('no'\) must be true or false"),
        (["eval.test_at_end=maybe"], r"eval\.test_at_end \('maybe'\) must be true or false"),
        (["logger.progress_bar=2"], r"logger\.progress_bar \(2\) must be true or false"),
        # an audit's (session 16): a string's truthiness turned LayerNorm on; a number where a list belongs; an
        # unknown compile mode failed at the first compiled step, after the run directory was written
        (["network.critic_layer_norm=no"], r"network\.critic_layer_norm \('no'\) must be true or false"),
        (["network.hidden_sizes=16"], r"network\.hidden_sizes \(16\) must be a non-empty list"),
        (["compile.mode=foo"], r"compile\.mode \('foo'\) must be null or one of default"),
        (["plan_cache_dir=123"], r"plan_cache_dir \(123\) must be a directory path or null"),
    ],
)
def test_bad_values_fail_naming_the_field(overrides, field):
    with pytest.raises(ValueError, match=field):
        validate_config(_compose(*overrides))


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["planner_data.bc_weight=1"],
            r"planner_data\.bc_weight \(1\) must be 0 unless planner_data\.scenes > 0",
        ),
        (
            ["planner_data.scenes=4", "planner_data.ratio=0.001"],
            r"planner_data\.ratio \(0\.001\) must be 0 or large enough for one planner row",
        ),
    ],
)
def test_settings_a_fresh_run_would_ignore_are_refused_but_saved_runs_stay_valid(overrides, message):
    """Silent no-ops in an ablation are refused at launch (trainers.train's main calls refuse_no_ops for
    fresh runs); validate_config, which also reads runs saved before the check, still accepts them."""
    from trainers.config import refuse_no_ops

    cfg = _compose(*overrides)
    validate_config(cfg)
    with pytest.raises(ValueError, match=message):
        refuse_no_ops(cfg)


def test_unknown_group_options_are_refused_naming_the_group():
    for group in ("mp", "phase", "dataset"):
        with pytest.raises(Exception, match=f"Could not find '{group}/nope'"):
            _compose(f"{group}=nope")


def test_quality_preset_changes_only_its_documented_levers():
    cfg = _compose("preset=quality")
    validate_config(cfg)
    assert cfg.network.critic_layer_norm and cfg.optim.utd_ratio == 1.0 and cfg.loss.target_entropy == "auto"
    assert cfg.planner_data.scenes == 0  # measured to anchor the policy to the planner's solutions
    default = _compose()
    for key in ("optim.lr", "optim.batch_size", "loss.gamma", "loss.tau", "loss.alpha_init", "loss.discount"):
        assert OmegaConf.select(cfg, key) == OmegaConf.select(default, key), key


def test_compile_auto_compiles_long_budgets_only(monkeypatch):
    import trainers.factory
    from trainers.factory import compile_enabled

    monkeypatch.setattr(trainers.factory, "compiler_available", lambda device: True)  # any test machine

    # auto by default: budgets of at least compile.min_updates (15k) gradient steps, where a compiler exists
    assert not compile_enabled(_compose())  # 5k steps
    assert compile_enabled(_compose("experiment=table4_3_angle"))  # 500k steps
    assert compile_enabled(_compose("preset=quality"))  # 20k steps
    assert not compile_enabled(_compose("preset=fast"))  # 20k steps at half a gradient step each
    assert not compile_enabled(_compose("experiment=table4_3_angle", "compile.enabled=false"))
    assert compile_enabled(_compose("compile.enabled=true"))
    with pytest.raises(ValueError, match=r"compile\.enabled"):
        validate_config(_compose("compile.enabled=sometimes"))


def test_threads_auto_gives_stacked_runs_the_cores_their_processes_share(monkeypatch):
    import trainers.config
    from trainers.config import process_threads

    monkeypatch.setattr(trainers.config, "usable_cores", lambda: 8)
    cfg = _compose()  # threads=auto by default
    assert process_threads(cfg) == 1  # a single run: ~5 % from a second thread is not worth a core
    assert process_threads(cfg, runs=12) == 8
    assert process_threads(cfg, runs=6, processes=2) == 4
    assert process_threads(cfg, runs=2, processes=16) == 1
    assert process_threads(_compose("threads=3"), runs=12) == 3  # as configured
    assert process_threads(_compose("threads=null"), runs=12) is None  # torch's default


def test_compile_auto_stays_eager_without_a_compiler(monkeypatch):
    import torch._inductor.cpp_builder

    from trainers.factory import compile_enabled

    def no_compiler():
        raise RuntimeError("no C++ compiler found")

    monkeypatch.setattr(torch._inductor.cpp_builder, "get_cpp_compiler", no_compiler)
    assert not compile_enabled(_compose("experiment=table4_3_angle"))  # auto, 500k steps
    assert compile_enabled(_compose("experiment=table4_3_angle", "compile.enabled=true"))  # asked for: tried


def test_logger_video_is_off_by_default_a_bool_and_needs_moviepy_for_wandb(monkeypatch):
    import trainers.config

    assert _compose().logger.video is False
    validate_config(_compose("logger.video=true"))  # csv saves the frames as a tensor: nothing else needed
    for value, shown in (("1", "1"), ("sometimes", "'sometimes'")):
        with pytest.raises(ValueError, match=rf"logger\.video \({shown}\) must be true or false"):
            validate_config(_compose(f"logger.video={value}"))
    monkeypatch.setattr(trainers.config, "_HAS_MOVIEPY", False)
    with pytest.raises(ValueError, match=r"logger\.video \(True\) must be false with logger=wandb"):
        validate_config(_compose("logger=wandb", "logger.video=true"))
    validate_config(_compose("logger=none", "logger.video=true"))  # nothing to log to: ignored


def test_process_settings_apply_threads_and_the_allocator(monkeypatch):
    import trainers.config

    calls = []
    monkeypatch.setattr(trainers.config.torch, "set_num_threads", lambda n: calls.append(("threads", n)))
    monkeypatch.setattr(trainers.config, "keep_freed_memory", lambda: calls.append(("keep", None)) or True)
    monkeypatch.setattr(trainers.config, "usable_cores", lambda: 2)
    trainers.config.apply_process_settings(_compose(), runs=12)
    assert calls == [("threads", 2), ("keep", None)]
    calls.clear()
    trainers.config.apply_process_settings(_compose("keep_freed_memory=false", "threads=null"))
    assert calls == []
    old = _compose()
    OmegaConf.set_struct(old, False)
    del old["keep_freed_memory"]  # a config saved before the key: kept (speed and memory only, not results)
    trainers.config.apply_process_settings(old)
    assert calls == [("threads", 1), ("keep", None)]


def test_the_batched_launcher_tells_each_group_how_many_processes_share_the_machine(monkeypatch):
    import trainers.train
    from trainers.launcher import _train_group

    seen = []
    monkeypatch.setattr(trainers.train, "train_many", lambda group, processes: seen.append(processes))
    _train_group([], 3)
    assert seen == [3]


def test_sweep_run_directories_stay_within_file_name_limits():
    """A sweep's run directory is named by its overrides; a long list (an ablation with many of them) keeps
    its readable beginning and a hash of the whole, within the 255 bytes a file name may have, distinct for
    lists that differ only at the end. Short names stay as they are."""
    from trainers.config import RUN_DIRNAME_MAX_BYTES, run_dirname

    short = "dataset=angle,mp=promp,phase=linear,seed=0"
    assert run_dirname(short) == short
    long = ",".join(f"env.overrides.reward_weights.r_{i}=0.{i}" for i in range(40))
    names = {run_dirname(long + ",seed=0"), run_dirname(long + ",seed=1")}
    assert len(names) == 2
    for name in names:
        assert len(name.encode()) == RUN_DIRNAME_MAX_BYTES <= 255 and name.startswith(long[:100])
    multibyte = "dataset.name=" + "Ä" * 150  # never cut inside a character
    assert len(run_dirname(multibyte).encode()) <= RUN_DIRNAME_MAX_BYTES
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        cfg = compose("train", return_hydra_config=True)
    assert "hvmp_run_dirname" in OmegaConf.to_container(cfg.hydra.sweep)["subdir"]


def test_added_keys_are_refused_in_the_declared_sections_only():
    """``+section.key=`` in a section train.yaml declares adds a key nothing reads; groups (also ones on
    hydra.searchpath), ``++`` and the open sections (env.overrides, planner, planner_data) pass."""
    from trainers.config import refuse_added_keys

    with pytest.raises(ValueError, match=r"network\.dropout: not a key of configs/train\.yaml"):
        refuse_added_keys(["seed=1", "+network.dropout=0.5"])
    refuse_added_keys(
        ["+my_group=option", "++network.hidden_sizes=[8]", "+env.overrides.k_col=1", "+planner.horizon=3"]
    )
