"""``classroom status``: what a running teacher service holds, and the current curricula.

classroom status                      # every classroom, its students and episodes
classroom status walker               # the students of one classroom
classroom status walker s0            # one student's curriculum (mixture, ALP, IN index)
classroom status walker --plot c.png  # the Gaussians over the task space, per student

With a CLASSROOM, classroom teaching is shown too: the classroom's pool of elders (kind,
pre-test and final scores, prior size) and, for each classroom-again student, the elder it
chose at its pre-test with the neighbours' distances and scores, and a warning when fewer
than k of its elders are of its own kind (then elders of other kinds can be chosen).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

__all__ = ["register"]


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "status", help="show the classrooms, students and curricula of a teacher service"
    )
    parser.add_argument("classroom", nargs="?", help="one classroom")
    parser.add_argument("student", nargs="?", help="one student of CLASSROOM")
    parser.add_argument("--address", default="127.0.0.1:50051", help="the service's host:port")
    parser.add_argument("--token-file", help="bearer token file (servers run with --token-file)")
    parser.add_argument("--tls-ca", help="PEM root certificate: connect with TLS")
    parser.add_argument("--timeout", type=float, default=10.0, help="deadline per call (s)")
    parser.add_argument("--recent", type=int, default=200, help="recent tasks to show/draw")
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    parser.add_argument(
        "--plot",
        metavar="FILE.png",
        help="draw the current Gaussians (coloured by ALP) and recent tasks of CLASSROOM's "
        "students (or of STUDENT)",
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from teacher_service.errors import ServiceError

    try:
        return _run(args)
    except ServiceError as error:  # the server's answer, e.g. NOT_FOUND or UNAVAILABLE
        print(f"classroom status: {error}", file=sys.stderr)
        return 1


def _run(args: argparse.Namespace) -> int:
    from teacher_service.auth import read_token_file
    from teacher_service.client import TeacherClient
    from teacher_service.threads import limit_threads

    limit_threads(1, include_torch=False)
    if args.student and not args.classroom:
        raise ValueError("give the classroom of the student")
    if args.plot and not args.classroom:
        raise ValueError("--plot needs a CLASSROOM (and optionally a STUDENT)")
    token = read_token_file(args.token_file) if args.token_file else None
    tls: bool | str = args.tls_ca or False
    with TeacherClient(args.address, token=token, tls=tls, timeout=args.timeout) as client:
        if args.classroom is None:
            report: dict[str, Any] = {
                "classrooms": [_classroom(c) for c in client.list_classrooms()]
            }
        else:
            classroom = client.get_classroom(args.classroom)
            report = _classroom(classroom)
            # A student the service cannot serve (unavailable) has no curriculum to show.
            ids = (
                [args.student]
                if args.student
                else [s.student_id for s in classroom.students if not s.unavailable]
            )
            views = {sid: client.curriculum(args.classroom, sid, recent=args.recent) for sid in ids}
            pool = client.pool(args.classroom)
            report["pool"] = [_member(m) for m in pool]
            elder_kinds = {m.student_id: m.kind for m in pool}
            kinds = {
                s.student_id: s.assessments.kind
                for s in classroom.students
                if s.assessments is not None
            }
            report["choices"] = {
                sid: _choice(v.classroom_choice, kinds.get(sid, ""), elder_kinds)
                for sid, v in views.items()
                if v.classroom_choice is not None
            }
            if args.student:
                report["curriculum"] = _curriculum(views[args.student])
            if args.plot:
                _plot(args.plot, classroom, views)
                report["plot"] = args.plot
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        _print(report)
    return 0


def _classroom(info: Any) -> dict[str, Any]:
    spec = info.spec
    return {
        "classroom": spec.classroom_id,
        "task_space": {"names": list(spec.names), "low": list(spec.low), "high": list(spec.high)},
        "reward_range": list(spec.reward_range),
        "students": [
            {
                "student": s.student_id,
                "algorithm": s.teacher.algorithm,
                "seed": s.teacher.seed,
                "episodes": s.episodes,
                "tasks_issued": s.tasks_issued,
                "outstanding_tasks": s.outstanding_tasks,
                "prior": s.prior_origin,
                "unavailable": s.unavailable,
            }
            for s in info.students
        ],
    }


def _member(member: Any) -> dict[str, Any]:
    return {
        "position": member.position,
        "student": member.student_id,
        "kind": member.kind,
        "pretest_episode": member.pretest_episode,
        "pretest_score": member.pretest_score,
        "final_score": member.final_score,
        "episodes": member.episodes,
        "prior_gmms": member.prior_gmms,
    }


def _choice(choice: Any, kind: str, elder_kinds: dict[str, str]) -> dict[str, Any]:
    return {
        "kind": kind,
        "kind_warning": _kind_warning(choice, kind, elder_kinds),
        "elders": list(choice.elders),
        "excluded": dict(choice.excluded),
        "k": choice.k,
        "pretrain_episodes": choice.pretrain_episodes,
        "pretest_due": choice.pretest_due,
        "elder": choice.elder,
        "pretest_episode": choice.pretest_episode,
        "neighbours": [
            {"elder": n.elder, "distance": n.distance, "score": n.score} for n in choice.neighbours
        ],
    }


def _kind_warning(choice: Any, kind: str, elder_kinds: dict[str, str]) -> str:
    """Why a student of ``kind`` can be taught by an elder of another kind ("" if it
    cannot, or if the student has no kind label to compare with).

    The k nearest elders are taken among every kind of the student's classroom, and the
    best final score among them wins: with fewer than k admitted elders of its own kind
    (k is 5 by default), the neighbours must include other kinds, and one of them can win.
    That is easy to miss with a small pool (docs/classroom-teaching.md, "Defaults").
    """
    if not kind:
        return ""
    admitted = [e for e in choice.elders if e not in choice.excluded]
    own = sum(1 for e in admitted if elder_kinds.get(e) == kind)
    if own >= choice.k or own == len(admitted):
        return ""
    which = "admitted elders" if choice.excluded else "elders"
    own_part = (
        f"none of its {len(admitted)} {which} is"
        if own == 0
        else (f"only {own} of its {len(admitted)} {which} {'is' if own == 1 else 'are'}")
    )
    return f"k = {choice.k} but {own_part} of kind {kind}: elders of other kinds can be chosen"


def _print_classroom_teaching(report: dict[str, Any]) -> None:
    pool = report.get("pool")
    if pool:
        print(f"pool: {len(pool)} elders")
        print(
            f"  {'#':>3} {'elder':<20} {'kind':<10} {'pre-test at':>11} {'pre-test':>9} "
            f"{'final':>9} {'episodes':>9} {'GMMs':>5}"
        )
        for m in pool:
            print(
                f"  {m['position']:>3} {m['student']:<20} {m['kind'] or '-':<10} "
                f"{m['pretest_episode']:>11} {m['pretest_score']:>9.2f} {m['final_score']:>9.2f} "
                f"{m['episodes']:>9} {m['prior_gmms']:>5}"
            )
    elif pool is not None:
        print("pool: empty")
    for sid, c in report.get("choices", {}).items():
        among = f"among {len(c['elders'])} elders, k = {c['k']}"
        if not c["elder"]:
            when = "due now" if c["pretest_due"] else f"after {c['pretrain_episodes']} episodes"
            print(f"  {sid}: no elder chosen yet ({among}); pre-test {when}")
        else:
            nearest = "; ".join(
                f"{n['elder']} d={n['distance']:.3f} score={n['score']:.2f}"
                for n in c["neighbours"]
            )
            print(
                f"  {sid}: chose {c['elder']} at episode {c['pretest_episode']} ({among}): "
                f"{nearest}"
            )
            for name, reason in c["excluded"].items():
                print(f"    set aside {name}: {reason}")
        if c["kind_warning"]:
            print(f"    warning: {c['kind_warning']}")


def _curriculum(view: Any) -> dict[str, Any]:
    state = view.state
    rewards = view.recent_rewards
    return {
        "algorithm": state.algorithm,
        "episodes": state.episodes,
        "fit_count": state.fit_count,
        "random_ratio": state.random_ratio,
        "in_index": state.in_index,
        "in_length": state.in_length,
        "version": view.version,
        "recent_mean_return": float(rewards.mean()) if rewards.size else None,
        "recent_episodes": int(rewards.size),
        "extra": {k: (None if v != v else v) for k, v in state.extra.items()},
        "gaussians": [
            {"weight": g.weight, "mean": list(g.mean), "alp": g.alp, "source": g.source}
            for g in state.gaussians
        ],
    }


def _plot(path: str, classroom: Any, views: dict[str, Any]) -> None:
    from orchestration.drawing import CurriculumPanel, save_curricula

    spec = classroom.spec
    panels = [
        CurriculumPanel(
            title=f"{spec.classroom_id}/{sid}: {v.state.algorithm}, {v.state.episodes} episodes",
            gaussians=v.state.gaussians,
            low=spec.low,
            high=spec.high,
            names=spec.names,
            recent_tasks=v.recent_tasks,
        )
        for sid, v in views.items()
    ]
    save_curricula(path, panels)


def _print(report: dict[str, Any]) -> None:
    classrooms = report.get("classrooms", [report])
    if not classrooms:
        print("no classrooms")
    for c in classrooms:
        space = c["task_space"]
        box = ", ".join(
            f"{n} in [{lo:g}, {hi:g}]"
            for n, lo, hi in zip(space["names"], space["low"], space["high"], strict=True)
        )
        print(f"classroom {c['classroom']}: {box}; rewards {c['reward_range']}")
        print(
            f"  {'student':<20} {'algorithm':<16} {'seed':>6} {'episodes':>9} {'issued':>9} "
            f"{'open':>5}  prior"
        )
        for s in c["students"]:
            if s.get("unavailable"):
                print(f"  {s['student']:<20} unavailable: {s['unavailable']}")
                continue
            print(
                f"  {s['student']:<20} {s['algorithm']:<16} {s['seed']:>6} {s['episodes']:>9} "
                f"{s['tasks_issued']:>9} {s['outstanding_tasks']:>5}  {s['prior'] or '-'}"
            )
    _print_classroom_teaching(report)
    curriculum = report.get("curriculum")
    if curriculum:
        in_part = (
            f", IN {curriculum['in_index']}/{curriculum['in_length']}"
            if curriculum["in_index"] is not None
            else ""
        )
        mean = curriculum["recent_mean_return"]
        print(
            f"curriculum: {curriculum['algorithm']}, {curriculum['episodes']} episodes, "
            f"{curriculum['fit_count']} fits, random ratio {curriculum['random_ratio']:g}{in_part}"
            + (f", recent mean return {mean:.1f}" if mean is not None else "")
        )
        for i, g in enumerate(curriculum["gaussians"]):
            mean_txt = ", ".join(f"{x:.3g}" for x in g["mean"])
            print(
                f"  gaussian {i}: weight {g['weight']:.3f}  ALP {g['alp']:.4f}  "
                f"mean ({mean_txt})  [{g['source']}]"
            )
    if "plot" in report:
        print(f"plot written to {report['plot']}")
