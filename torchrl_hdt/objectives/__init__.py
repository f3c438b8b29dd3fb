from torchrl_hdt.objectives.dt_loss import make_dt_loss

__all__ = ["make_dt_loss"]
