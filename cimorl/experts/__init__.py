"""Privileged sampling experts (paper Sec. V) that plan on a scenario's pure batched dynamics."""

from __future__ import annotations

from cimorl.experts._base import ExpertPolicy, Planner
from cimorl.experts.actor import ExpertActor
from cimorl.experts.budgeted import BudgetedExpertActor
from cimorl.experts.decentralised import DecentralisedPlanner
from cimorl.experts.factory import PLANNER_KINDS, make_planner
from cimorl.experts.momppi import MOMPPI, weighted_gaussian
from cimorl.experts.monts import MONTS
from cimorl.experts.scripted import ScriptedExpert
from cimorl.experts.tree import SearchTree

__all__ = [
    "MOMPPI",
    "MONTS",
    "PLANNER_KINDS",
    "BudgetedExpertActor",
    "DecentralisedPlanner",
    "ExpertActor",
    "ExpertPolicy",
    "Planner",
    "ScriptedExpert",
    "SearchTree",
    "make_planner",
    "weighted_gaussian",
]
