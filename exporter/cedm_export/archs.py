"""The six kinds, in one place: each kind's family (the reference module and its tensor layout),
whether it conditions on a histogram (the CE kinds) or on the return-to-go, whether it takes the
padding mask, and each CE kind's baseline. Every question about a kind (train, multirun, export,
golden, the CLI, the study and its report) is asked here. It imports no reference module at load
time: `module()` imports the one asked for."""

from dataclasses import dataclass

from .errors import CedmError
from .limits import BINS_MAX, MAX_EP_LEN


@dataclass(frozen=True)
class Arch:
    name: str
    family: str  # "dt", "dc" or "dmamba": the module, its blocks and tensor names
    histogram: bool  # conditions on a distribution-to-go (CE kinds) instead of the return-to-go

    def cond_dim(self, n_bins):
        return n_bins if self.histogram else 1

    def module(self):
        """The reference module's class."""
        if self.family == "dt":
            from .dt import DecisionTransformer

            return DecisionTransformer
        if self.family == "dc":
            from .dc import DecisionConvFormer

            return DecisionConvFormer
        from .dmamba import DecisionMamba

        return DecisionMamba

    def build(
        self,
        state_dim,
        act_dim,
        *,
        hidden,
        layers,
        context_len,
        n_bins,
        heads=1,
        activation="relu",
        conv_window=6,
        dropout=0.0,
    ):
        """The reference module of this kind at these sizes (DT's inner MLP is 4 x hidden, as
        every reference's; DC and DMamba hard-code exact GELU and one "head")."""
        cond = self.cond_dim(n_bins)
        cls = self.module()
        if self.family == "dt":
            return cls(
                state_dim,
                act_dim,
                hidden,
                layers,
                heads,
                4 * hidden,
                activation,
                context_len,
                MAX_EP_LEN,
                cond,
                dropout=dropout,
            )
        if self.family == "dc":
            return cls(state_dim, act_dim, hidden, layers, conv_window, context_len, MAX_EP_LEN, cond, dropout=dropout)
        return cls(state_dim, act_dim, hidden, layers, context_len, MAX_EP_LEN, cond, dropout=dropout)

    def takes_mask(self):
        """Only GPT-2 takes the padding mask; DC and DMamba see the padding as tokens."""
        return self.family == "dt"

    def baseline(self):
        """A CE kind's return-conditioned twin of the same family (cedt -> dt); None for a baseline."""
        if not self.histogram:
            return None
        return next(a.name for a in ARCHS.values() if a.family == self.family and not a.histogram)


ARCHS = {
    a.name: a
    for a in (
        Arch("dt", "dt", False),
        Arch("cedt", "dt", True),
        Arch("dc", "dc", False),
        Arch("cedc", "dc", True),
        Arch("dmamba", "dmamba", False),
        Arch("cedmamba", "dmamba", True),
    )
}
NAMES = tuple(ARCHS)
# (CE kind, its baseline) for each family, in the registry's order: the paper's Tables 1, 2, 3
CE_PAIRS = tuple((a.name, a.baseline()) for a in ARCHS.values() if a.histogram)


def get(name, error=CedmError):
    if name not in ARCHS:
        raise error(f"--arch {name} is not one of {', '.join(NAMES)}")
    return ARCHS[name]


def check_bins(n_bins, error=CedmError):
    """The histogram width every tool accepts (the runtime's limit; one bin is no histogram)."""
    if not 2 <= int(n_bins) <= BINS_MAX:
        raise error(
            f"--n-bins {n_bins} is outside 2..{BINS_MAX} (one bin says nothing; {BINS_MAX} is the runtime's limit)"
        )
