"""HDT's networks (plain ``nn.Module``s) and their TensorDict wrappers."""
from torchrl_hdt.modules.actors import (
    ActorKeys,
    HyperNetworkModule,
    RolloutContext,
    make_dt_actor,
    make_hdt_actor,
    make_pdt_actor,
)
from torchrl_hdt.modules.adapters import (
    IA3,
    Adapter,
    adapter_modules,
    adapter_parameters,
    freeze_all_but_adapters,
    inject_adapters,
)
from torchrl_hdt.modules.decision_transformer import (
    DecisionTransformer,
    DecisionTransformerBlock,
    predict_last_step,
)
from torchrl_hdt.modules.gpt2_backbone import GPT2Backbone
from torchrl_hdt.modules.hypernetwork import HyperNetwork
from torchrl_hdt.modules.normalization import StateNormalizer
from torchrl_hdt.modules.prompt import PromptEmbedding, PromptTuner
from torchrl_hdt.modules.specs import (
    AdapterSpec,
    BackboneSpec,
    HDTSpec,
    HyperNetworkSpec,
    available_backbones,
    build_adapters,
    build_backbone,
    build_hdt,
    build_hypernetwork,
    register_backbone,
)
