# The project's Decision Transformer (torchrl_hdt.modules.DecisionTransformer); the model preset
# sets its sizes (embed_dim, n_layers, n_heads, context, max_timestep, dropout, prompt_length).
name: decision_transformer
_target_: torchrl_hdt.modules.specs.build_backbone
