# TorchRL's GPT2-based torchrl.modules.DecisionTransformer behind adapter slots
# (torchrl_hdt.modules.gpt2_backbone.GPT2Backbone; needs transformers), at the model preset's
# sizes: python examples/meta_lfo.py model/backbone=torchrl_gpt2
# A backbone of your own: register_backbone("mine", factory) and name: mine, or point _target_
# at a callable (obs_dim, act_dim, name, embed_dim, n_layers, ...) -> nn.Module.
name: torchrl_gpt2
_target_: torchrl_hdt.modules.specs.build_backbone
