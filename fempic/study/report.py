"""diagnosis.md: a diagnosis (fempic.study.diagnosis.diagnose's or diagnose_causes' dict) in
words, with the ranked candidates and, for several causes, the sequence of steps.  It reads
the dict only: every figure it prints is in diagnosis.json."""
from __future__ import annotations

import math

from fempic.study.effects import EFFECTS

__all__ = ["report_md"]


def _noise_md(noise):
    """The sentence on the simulation's noise against the data's own error."""
    K, s1, s, sd = (noise.get(k) for k in ("members", "s_sim_one_run", "s_sim", "data_error"))
    if K is None:
        return ""
    w, T, s0 = (noise.get(k) for k in ("window_factor", "sample_window", "s_sim_case_window"))
    runs = "run" if K == 1 else f"seed ensemble of {K} runs"
    each = f"one {runs}" if K == 1 else f"the mean of a {runs}"
    if w and w > 1:
        each += (f" over a sample window of {T:.3g} s, {w}x the case's (one run: s_sim "
                 f"{s0:.3g} over the case's window, {s1:.3g} over this one)")
    elif K > 1:
        each += f" (one run: {s1:.3g})"
    tried, after = noise.get("window_tried"), ""
    t_data, longest = noise.get("data_averaging_time"), noise.get("window_longest")
    if t_data is not None and longest is not None and noise.get("window_asked", 1) > longest:
        after += (f" The data were averaged over {t_data:.3g} s, so no run is averaged over "
                  f"more than {longest}x the case's window ({T:.3g} s): a flow still settling "
                  "is compared over the data's own stretch.")
    if tried and not tried["pays"]:
        after += (f" A {tried['factor']}x longer window, tried on the base and its re-seed, "
                  f"gave one run's s_sim {tried['s_sim']:.3g} against {s0:.3g} over the "
                  "case's: it did not average the noise, so the case's window was kept.")
    win = noise.get("windows")
    if win and win["shortest"] < 0.9 * win["longest"]:
        after += (f" The {win['runs']} runs of the base and its re-seed averaged over "
                  f"{win['shortest']:.3g}-{win['longest']:.3g} s: they are not alike.")
    if win and win["quasi_steady"] < win["runs"]:
        after += (f" {win['runs'] - win['quasi_steady']} of the {win['runs']} runs of the base "
                  "and its re-seed never reached a quasi-steady flux: their averages hold "
                  "the transient, and a longer time.end is the remedy.")
    F = noise.get("data_noise")
    if F:
        after += (f" The data, averaged over {t_data:.3g} s, carry the flow's own fluctuations "
                  f"too: along each response their noise has {F:.3g}x the variance of a model "
                  "evaluation's, and the stderr counts it.")
    if sd is None:
        return (f"Each model evaluation is {each}, s_sim {s:.3g}; the data give no vy_err, so "
                "the simulation's noise is not compared with theirs." + after)
    verdict = ("below the data's own error" if s <= sd else
               f"above the data's own error, by {s / sd:.2g}x: {math.ceil((s1 / sd) ** 2)} "
               "members would bring it below; the fit's errors include it")
    return f"Each model evaluation is {each}: s_sim {s:.3g}, {verdict} ({sd:.3g})." + after


def report_md(rep, case_path):
    """diagnosis.md: the diagnosis `rep` (diagnose's dict) in words and a ranked table."""
    g = rep["gain"]
    lines = [f"# Diagnosis of {case_path}", ""]
    if rep["cause"] == "none" and rep.get("rejected"):
        rj = rep["rejected"]
        lines += [f"**Cause: none.** The best candidate, {rj['name']}, lowers chi^2 on the fit's "
                  f"data by more than {rep['thresholds']['cause_chi2']:.1f} (the 1 % level over "
                  f"{len(rep['candidates'])} candidates) but not the deviation on the held-out "
                  f"data ({rj['held_out_before']:.3f} -> {rj['held_out_after']:.3f}): it fits "
                  "the noise of the lines it was fitted on."]
    elif rep["cause"] == "none":
        lines += ["**Cause: none.** No candidate lowers chi^2 below the case as given by more "
                  f"than {rep['thresholds']['cause_chi2']:.1f} (the 1 % level over "
                  f"{len(rep['candidates'])} candidates): the case agrees with the data within "
                  "the noise."]
    else:
        c = next(x for x in rep["candidates"] if x["name"] == rep["cause"])
        (pn, pv), = c["fitted"].items()
        lines += [f"**Cause: {rep['cause']}** ({c['kind']}; {EFFECTS[rep['cause']].doc}): "
                  f"fitted {pn} = {pv['value']:.4g} +- {pv['stderr']:.2g}."]
        if c["at_bound"]:
            lines += ["", "The fit ends at the edge of the searched range: the true cause may "
                      "lie outside it, or be a candidate that was not tried."]
        if rep["confounded_with"]:
            th = rep["thresholds"]
            lines += ["", "Not distinguishable from it on this data (chi^2 within "
                      f"{th['confound_chi2']} and {th['confound_z']} times the chance "
                      "difference its runs' "
                      f"noise gives): {', '.join(rep['confounded_with'])}."]
    nan = float("nan")
    hb, ha = g.get("held_out_delta_before", nan), g.get("held_out_delta_after", nan)
    lines += ["", "| | Delta (eq. 13), all points | held-out |", "|---|---|---|",
              f"| case as given | {g['delta_before']:.3f} | {hb:.3f} |",
              f"| with the cause fitted | {g['delta_after']:.3f} | {ha:.3f} |",
              "", f"Held-out lines (not used by the fit): {rep['data']['held_out_lines']} "
              f"({rep['data']['hold_out_rule']}"
              + (f"; {rep['data']['held_out_gap'] * 1e3:.1f} mm from the nearest fit line"
                 if rep['data']['held_out_gap'] is not None else "") + "); "
              + (f"held-out points used {g['held_out_points']['used']}, excluded (below 5 % of "
                 f"the median speed) {g['held_out_points']['excluded']}, empty in the model "
                 f"where the data flow (counted as 100 % misses) "
                 f"{g['held_out_points']['missed_before']} as given, "
                 f"{g['held_out_points']['missed_after']} fitted; "
                 if "held_out_points" in g else "")
              + f"m_dot in the fit: {rep['data']['m_dot_in_fit']}.  Noise: simulation "
              f"{rep['noise']['s_sim']:.3g} (relative), camera: {rep['noise']['camera']}.",
              "", _noise_md(rep["noise"]), "",
              "| rank | candidate | kind | fitted | chi^2/dof | Delta | refined by runs |",
              "|---|---|---|---|---|---|---|"]
    for c in rep["candidates"]:
        (pn, pv), = c["fitted"].items()
        how = ("exact (no run)" if c["refined"] == "exact" else
               "yes" if c["refined"] else "no (linear)")
        lines.append(f"| {c['rank']} | {c['name']} | {c['kind']} | {pv['value']:.4g} +- "
                     f"{pv['stderr']:.2g} | {c['score']:.3g} | {c['delta_after']:.3f} | {how} |")
    lines += ["", f"Base case: chi^2/dof {rep['base']['score']:.3g}, m_dot "
              f"{rep['base']['mass_flux']:.1f} (measured {rep['data']['m_dot_measured']})."]
    if rep.get("max_causes", 1) > 1:
        ga = rep["gain_all"]
        lines += ["", f"## Causes, one after the other (--max-causes {rep['max_causes']})", "",
                  "Each cause set at its fitted value, then the diagnosis again "
                  + ("until it named no cause." if rep["stopped"] == "none"
                     else f"until {rep['max_causes']} causes were set."), "",
                  "| step | cause | kind | fitted | Delta, before -> after | held-out | "
                  "confounded with |", "|---|---|---|---|---|---|---|"]
        for c in rep["causes"]:
            g = c["gain"]
            lines.append(
                f"| {c['step']} | {c['name']} | {c['kind']} | {c['value']:.4g} +- "
                f"{c['stderr']:.2g} | {g['delta_before']:.3f} -> {g['delta_after']:.3f} | "
                f"{g.get('held_out_delta_before', nan):.3f} -> "
                f"{g.get('held_out_delta_after', nan):.3f} | "
                f"{', '.join(c['confounded_with']) or '-'} |")
        lines += ["", f"With every cause set: Delta {ga['delta_before']:.3f} -> "
                  f"{ga['delta_after']:.3f}, held out "
                  f"{ga.get('held_out_delta_before', nan):.3f} -> "
                  f"{ga.get('held_out_delta_after', nan):.3f}."]
    if rep.get("failed_runs"):
        lines += ["", "Runs that failed twice (once more with another seed), left out:"]
        lines += [f"- {what}: {why.splitlines()[0]}" for what, why in rep["failed_runs"].items()]
    return "\n".join(lines) + "\n"
