"""The two policy networks of the paper: an MLP on the current observation and an LSTM over the trajectory.

Both map the normalized input [z, o_robot] to the normalized 7-dim action.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class MLPPolicy(nn.Module):
    """2 hidden layers x 128, ReLU, 20 % dropout (PAPER)."""

    recurrent = False

    def __init__(self, in_dim: int, out_dim: int = 7, hidden: int = 128, dropout: float = 0.2) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, out_dim),
        )

    def forward(self, x: Tensor) -> Tensor:
        """(B, in_dim) -> (B, out_dim)."""
        return self.net(x)


LSTMState = tuple[Tensor, Tensor]


class LSTMPolicy(nn.Module):
    """2 MLP layers x 100 (10 % dropout) with layer norm, one LSTM layer of 100, a linear output (PAPER)."""

    recurrent = True

    def __init__(self, in_dim: int, out_dim: int = 7, hidden: int = 100, dropout: float = 0.1) -> None:
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Linear(in_dim, hidden),
            nn.LayerNorm(hidden),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, hidden),
            nn.LayerNorm(hidden),
            nn.ReLU(),
            nn.Dropout(dropout),
        )
        self.lstm = nn.LSTM(hidden, hidden, batch_first=True)
        self.head = nn.Linear(hidden, out_dim)

    def forward(self, x: Tensor, state: LSTMState | None = None) -> tuple[Tensor, LSTMState]:
        """(B, T, in_dim) and the previous state -> (B, T, out_dim) and the new state."""
        out, new_state = self.lstm(self.encoder(x), state)
        return self.head(out), new_state


def make_policy_net(kind: str, in_dim: int, mlp_hidden: int = 128, mlp_dropout: float = 0.2) -> MLPPolicy | LSTMPolicy:
    """The policy network named by a config's `policy` field (the MLP `mlp_hidden` wide, with `mlp_dropout`)."""
    if kind == "mlp":
        return MLPPolicy(in_dim, hidden=mlp_hidden, dropout=mlp_dropout)
    if kind == "lstm":
        return LSTMPolicy(in_dim)
    raise ValueError(f"unknown policy {kind!r}: use 'mlp' or 'lstm'")


def detach_state(state: LSTMState) -> LSTMState:
    """Cut the graph between truncated-backprop windows."""
    return state[0].detach(), state[1].detach()


def zero_state(net: LSTMPolicy, batch: int, device: torch.device | str = "cpu") -> LSTMState:
    """The LSTM's initial state for `batch` sequences."""
    h = torch.zeros(1, batch, net.lstm.hidden_size, device=device)
    return h, h.clone()
