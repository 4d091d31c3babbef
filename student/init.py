"""Initialise a student from the teacher where shapes allow.

Weight selection (Xu et al., "Initializing Models with Larger Ones", ICLR 2024): a parameter of the
same shape is copied; a smaller one takes a structured subset of the teacher's. Along a dimension
of size c * D_t + r in the teacher (c chunks of the model width plus r fixed inputs: the 9 adaLN
chunks, the [last, pooled] concatenation, the feed-forward's 4 D hidden units, a lane token's D + 6
inputs) the student, of size c * D_s + r, takes the first D_s entries of every chunk and the r fixed
ones; heads are contiguous in the width, so the first D_s columns are whole heads when the head
width matches. Stacked layers are mapped by depth: student block j of L_s takes teacher block
round((j + 1) L_t / L_s) - 1, so the last student block starts from the last teacher block.
The denoiser's parameters are selected along its own width (`denoiser_d_model`, which a student
may set narrower than its encoder's): its inputs from z_style keep the encoder's width, so an
encoder kept at the teacher's width is copied whole and only the denoiser is selected.
Anything that fits none of these starts from its fresh initialisation (reported).
"""

from __future__ import annotations

import re

import torch

LAYER_LISTS = ("encoder.st", "encoder.agent_attn", "encoder.fusion", "denoiser.blocks")


def layer_map(n_student: int, n_teacher: int) -> list[int]:
    return [max(0, round((j + 1) * n_teacher / n_student) - 1) for j in range(n_student)]


def _dim_index(n_t: int, n_s: int, d_t: int, d_s: int) -> torch.Tensor | None:
    if n_t == n_s:
        return torch.arange(n_t)
    c, r = divmod(n_t, d_t)
    if c >= 1 and n_s == c * d_s + r:
        idx = [k * d_t + i for k in range(c) for i in range(d_s)] + [c * d_t + j for j in range(r)]
        return torch.tensor(idx)
    if n_s < n_t:
        return torch.arange(n_s)          # leading entries (per-head parameters, tables)
    return None


def _teacher_name(name: str, maps: dict[str, list[int]]) -> str:
    for prefix, m in maps.items():
        mt = re.match(rf"^{re.escape(prefix)}\.(\d+)\.(.*)$", name)
        if mt:
            return f"{prefix}.{m[int(mt.group(1))]}.{mt.group(2)}"
    return name


def init_from_teacher(student: torch.nn.Module, teacher: torch.nn.Module) -> dict:
    """Copy / select the teacher's weights into the student in place; returns what was done."""
    widths = {"": (student.cfg.d_model, teacher.cfg.d_model),                # the encoder's
              "denoiser.": (student.cfg.den_dim, teacher.cfg.den_dim)}
    maps = {}
    for prefix in LAYER_LISTS:
        ls, lt = _get(student, prefix), _get(teacher, prefix)
        if ls and lt:
            maps[prefix] = layer_map(len(ls), len(lt))
    t_state = teacher.state_dict()
    s_state = student.state_dict()
    report = {"copied": [], "selected": [], "fresh": []}
    new = {}
    for name, v in s_state.items():
        tn = _teacher_name(name, maps)
        tv = t_state.get(tn)
        if tv is None or tv.dim() != v.dim() or tv.dtype != v.dtype:
            report["fresh"].append(name)
            continue
        if tv.shape == v.shape:
            new[name] = tv.clone()
            report["copied"].append(name)
            continue
        d_s, d_t = widths["denoiser." if name.startswith("denoiser.") else ""]
        idx = [_dim_index(nt, ns, d_t, d_s) for nt, ns in zip(tv.shape, v.shape)]
        if any(i is None for i in idx):
            report["fresh"].append(name)
            continue
        w = tv
        for dim, i in enumerate(idx):
            w = w.index_select(dim, i)
        new[name] = w.clone()
        report["selected"].append(name)
    student.load_state_dict({**s_state, **new})
    n = lambda names: int(sum(s_state[k].numel() for k in names))  # noqa: E731
    return {"layer_maps": maps, "copied": len(report["copied"]), "selected": len(report["selected"]),
            "fresh": report["fresh"], "parameters_from_teacher": n(report["copied"]) + n(report["selected"]),
            "parameters_fresh": n(report["fresh"])}


def _get(model, dotted: str):
    obj = model
    for part in dotted.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            return None
    return obj
