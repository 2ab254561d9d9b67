"""TransFuser and Latent TransFuser (NAVSIM's baselines): `agent` (registered as "transfuser" and "ltf"),
`model` (the encoder and its heads), `features` (its inputs and targets), `loss`."""

from e2e.agents.transfuser.agent import TransfuserAgent

__all__ = ["TransfuserAgent"]
