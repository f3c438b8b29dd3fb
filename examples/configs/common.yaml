# The options every example shares (examples/configs/meta_lfo.yaml and meta_il.yaml add theirs).
# The pipeline settings (data, offline, il, lfo, eval, log, context, device, ...) come from the
# training preset (torchrl_hdt.train.config.TRAINING_PRESETS), the model from the model preset
# (torchrl_hdt.presets.MODEL_PRESETS); see every key: python examples/meta_lfo.py --help
suite: pointmaze          # task suite: pointmaze, metaworld-ml45 or metaworld-ml45-one-goal
init: hypernet            # adapter initialisation: hypernet (HDT) or random (HDT-Rand)
seeds: [0]                # adaptation seeds (data efficiency: mean of the two smallest over seeds)
tasks: []                 # test task names (default: every test task), e.g. tasks=[s3_2-g1_1]
data_dir: ""              # expert dataset directory (default: <run_dir>/data)
episode_steps: 0          # episode length (0: the suite's: 300 PointMaze, 200 Meta-World)
suite_kwargs: {}          # suite options, e.g. suite_kwargs={goal_observable:false} for PointMaze
workers: 2                # expert data collection processes
threads: 2                # torch intra-op threads
seed: 0                   # seed of data collection and offline training
