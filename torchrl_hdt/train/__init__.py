"""The four algorithms as resumable stages, and evaluation."""
from torchrl_hdt.train.adapt import Adaptation, demo_without_actions, meta_il, meta_lfo, prepare_adaptation
from torchrl_hdt.train.config import TRAINING_PRESETS, PipelineConfig, get_training_preset
from torchrl_hdt.train.evaluate import data_efficiency, evaluate, first_success
from torchrl_hdt.train.learner import Learner
from torchrl_hdt.train.offline import fit_offline, pretrain_dt, set_normalization, train_hypernetwork
from torchrl_hdt.train.stage import GeneratorState, Stage
