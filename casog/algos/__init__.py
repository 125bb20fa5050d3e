"""CASOG and the baselines (BC, discrete BCQ, discrete CQL) on one network, with pure losses."""

from casog.algos.base import Algorithm, Batch, loss_dict
from casog.algos.bc import BC
from casog.algos.bcq import BCQ
from casog.algos.casog import Casog
from casog.algos.cql import CQL

ALGORITHMS: dict[str, type[Algorithm]] = {"casog": Casog, "bc": BC, "bcq": BCQ, "cql": CQL}

__all__ = ["ALGORITHMS", "Algorithm", "BC", "BCQ", "Batch", "CQL", "Casog", "loss_dict"]
