"""The verdict of a diagnosis: no significant gap, an identified effect, or unexplained (docs/diagnosis.md, "Verdict").

:class:`VerdictRules` is a part of :class:`diagnosis.core.Diagnosis`: it reads the base gap, the
floor, the candidates' held-out closure and their evidence groups that the diagnosis measured.
"""

from __future__ import annotations

import numpy as np

from .options import GROUP_NAMES


class VerdictRules:
    """The verdict's rules (a mixin of :class:`diagnosis.core.Diagnosis`)."""

    def group_closure(self, parts: dict) -> dict:
        """Per evidence group: its share of the base gap, whether it is significant on its own, and the
        fraction of it that ``parts`` closes.

        A group is significant when the bootstrap 90 % interval of its gap over the campaign's noise
        floor, ``sum(base_g - floor_g) / sum(floor)``, lies above ``Options.gap_rel_min``: the same
        test as the campaign's, on that group's evidence alone.
        """
        opt = self.opt
        gaps = {g: float(np.sum(self.parts_base[g] - self.parts_floor[g])) for g in self.parts_base}
        tot = sum(max(v, 0.0) for v in gaps.values())
        out = {}
        for k, (g, gap) in enumerate(gaps.items()):
            share = max(gap, 0.0) / tot if tot > 0 else 0.0
            clo = 1.0 - float(np.sum(parts[g] - self.parts_floor[g])) / gap if gap > 0 else float("nan")
            rel, ci = self._boot(self.parts_base[g] - self.parts_floor[g], self.floor, opt.seed + 31 + k)
            out[g] = {
                "share": round(share, 4),
                "closed": round(clo, 4) if np.isfinite(clo) else None,
                "gap_rel_floor": round(rel, 4),
                "ci90": [round(x, 4) for x in ci],
                "significant": bool(np.isfinite(ci[0]) and ci[0] >= opt.gap_rel_min),
            }
        return out

    def open_groups(self, groups: dict) -> list:
        """The evidence groups an explanation leaves open (module doc): each group that holds at least
        ``Options.group_share`` of the gap or is significant on its own must be closed at least
        ``Options.group_closed_min``."""
        opt = self.opt
        return [
            g
            for g, v in groups.items()
            if (v["share"] >= opt.group_share or v["significant"]) and (v["closed"] or 0.0) < opt.group_closed_min
        ]

    def chosen(self):
        """The fit the verdict names (best single effect or the pair), or None."""
        if self.pair is not None and self.pair.closure[0] > self.closure[self.ranked[0]][0]:
            return self.pair
        return self.fits[self.ranked[0]] if self.ranked else None

    def base_significant(self) -> bool:
        """True when the base model's own gap is beyond its noise floor: the 90 % interval of
        ``sum(G_base - floor) / sum(floor)`` lies above ``Options.unexplained_min``.

        A gap that no candidate explains is called ``unexplained`` only then.  Below it the gap above
        the floor is no larger than the floor itself, which is what a correct model of another but
        equivalent implementation can show (the floor's replicates cannot contain every difference
        of the truth's numerics): such a campaign reads ``no_significant_gap`` unless a candidate
        identifies something (its held-out gain significant, module doc).
        """
        lo = self.excess_ci[0]
        return bool(np.isfinite(lo) and lo > self.opt.unexplained_min)

    def _within_floor(self) -> dict:
        """The verdict of a gap at its floor that no candidate identifies (:meth:`base_significant`)."""
        e0 = self.ranked[0] if self.ranked else None
        best = f"; best {e0} closes {self.closure[e0][0]:.2f} of it" if e0 else ""
        return {
            "status": "no_significant_gap",
            "effect": None,
            "reason": f"base-model gap {self.excess:.3f} of the noise floor (90 % CI "
            f"{self.excess_ci[0]:.3f}..{self.excess_ci[1]:.3f}) reaches the floor itself "
            f"({self.opt.unexplained_min}) and no candidate identifies it{best}",
        }

    def verdict(self) -> dict:
        """``{"status", "effect", ...}`` (module doc)."""
        opt = self.opt
        best = self.chosen()
        if not self.significant:
            return {
                "status": "no_significant_gap",
                "effect": None,
                "reason": f"base-model gap {self.excess:.3f} of the noise floor (90 % CI "
                f"{self.excess_ci[0]:.3f}..{self.excess_ci[1]:.3f}) and no candidate's held-out "
                f"gain reaches {opt.gap_rel_min} of it",
            }
        if best is not None:
            names = [c.effect for c in best.cands]
            clo, ci = best.closure or self.closure[names[0]]
            groups = self.group_closure(best.parts)
            left = self.open_groups(groups)
            if clo >= opt.identify_min and ci[0] > 0 and not left:
                out = {
                    "status": "identified",
                    "effect": names[0],
                    "heldout_gap_closed": round(clo, 4),
                    "ci90": [round(x, 4) for x in ci],
                    "by_evidence": groups,
                }
                if len(names) > 1:
                    out["effects"] = names
                return out
            if not self.base_significant():  # a partial explanation of a gap at its floor
                return self._within_floor()
            if clo >= opt.identify_min and ci[0] > 0:
                w = self.where(3)
                return {
                    "status": "unexplained",
                    "effect": None,
                    "partial": names,
                    "reason": f"{'+'.join(names)} closes {clo:.2f} of the held-out gap but leaves the "
                    f"{', '.join(GROUP_NAMES[g] for g in left)} gap open",
                    "by_evidence": groups,
                    "where": ", ".join(
                        f"{c['signal']} {c['phase']} {c['speed_band']} km/h ({c['share']:.0%})" for c in w
                    ),
                }
        if not self.base_significant():
            return self._within_floor()
        w = self.where(3)
        desc = ", ".join(f"{c['signal']} {c['phase']} {c['speed_band']} km/h ({c['share']:.0%})" for c in w)
        e0 = self.ranked[0] if self.ranked else None
        if e0 is None:
            reason = "no candidates"
        elif best is not None and clo >= opt.identify_min:
            reason = (
                f"{'+'.join(names)} closes {clo:.2f} of the held-out gap but its 90 % interval "
                f"{ci[0]:.2f}..{ci[1]:.2f} does not exclude zero"
            )
        else:
            reason = (
                f"no candidate closes {opt.identify_min:.0%} of the held-out gap (best {e0}: {self.closure[e0][0]:.2f})"
            )
        return {"status": "unexplained", "effect": None, "reason": reason, "where": desc}
