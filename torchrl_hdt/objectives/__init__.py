from torchrl_hdt.objectives.action_mse import ActionMSELoss

__all__ = ["ActionMSELoss"]
