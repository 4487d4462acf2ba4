"""A scripted model that writes the code a good model would (for tests without the model)."""
import re

from services.planner.llm_client import ScriptedLanguageModel


def _query(prompt: str) -> str:
    return re.findall(r"# Query: (.*)\n", prompt)[-1].rstrip(".?")


def _target(query: str, prompt: str) -> str:
    objects = re.findall(r"# objects = \[(.*)\]\n", prompt)[-1]
    names = re.findall(r"'([^']+)'", objects)
    for name in names:
        if name in query:
            return name
    return names[0]


def oracle_code(prompt: str, request) -> str:
    """Code for the LMP whose prompt this is; ``# Decision:`` is followed if present."""
    if request.options is not None:
        decision = re.findall(r"# Decision: (\w+)", prompt.split("# Query:")[-1])
        return decision[0] if decision and decision[0] in request.options else request.options[0]
    header = prompt.splitlines()[0]
    query = _query(prompt)
    tail = prompt.rsplit("# Query:", 1)[1].split("\n", 1)[1]
    if header.startswith("# Planner"):
        decision = re.findall(r"# Decision: (\w+)", tail)
        obj = decision[0] if decision else _target(query, prompt)
        if "composer(" not in tail:
            return f'composer("pick up the {obj}")\n# done'
        if re.search(r"\b(into|away)\b", query) and "drop it" not in tail:
            # a put-into: after the pick-up slot, the drop (its slot the decoder fills)
            return f'")\ncomposer("drop it into the {obj}")\n# done'
        return '")\n# done'      # after the decoder chose the object slot
    if header.startswith("# Composer") and query.startswith("drop it into"):
        obj = _target(query, prompt)
        return (f"movable = parse_query_obj('gripper')\n"
                f"affordance_map = get_affordance_map('a point 20cm above the {obj}')\n"
                f"gripper_map = get_gripper_map('closed everywhere')\n"
                f"execute(movable, affordance_map=affordance_map, gripper_map=gripper_map)\n"
                f"gripper_map = get_gripper_map('open everywhere')\n"
                f"execute(movable, affordance_map=affordance_map, gripper_map=gripper_map)\n# done")
    if header.startswith("# Composer"):
        obj = _target(query, prompt)
        return (f"movable = parse_query_obj('gripper')\n"
                f"affordance_map = get_affordance_map('the center of the {obj}')\n"
                f"gripper_map = get_gripper_map('open everywhere except 1cm around the {obj}')\n"
                f"execute(movable, affordance_map=affordance_map, gripper_map=gripper_map)\n"
                f"affordance_map = get_affordance_map('a point 15cm above the {obj}')\n"
                f"gripper_map = get_gripper_map('closed everywhere')\n"
                f"execute(movable, affordance_map=affordance_map, gripper_map=gripper_map)\n# done")
    obj = _target(query, prompt)
    if header.startswith("# get_affordance_map"):
        height = re.search(r"(\d+)cm above", query)
        z = f"min(z + cm2index({height.group(1)}, 'z'), 99)" if height else "z"
        return (f"{obj} = detect('{obj}')\naffordance_map = get_empty_affordance_map()\n"
                f"x, y, z = {obj}.position\naffordance_map[x, y, {z}] = 1\nret_val = affordance_map\n# done")
    if header.startswith("# get_gripper_map"):
        if "closed everywhere" in query:
            return ("gripper_map = get_empty_gripper_map()\ngripper_map[:, :, :] = 0\n"
                    "ret_val = gripper_map\n# done")
        if query == "open everywhere":
            return "gripper_map = get_empty_gripper_map()\nret_val = gripper_map\n# done"
        return (f"{obj} = detect('{obj}')\ngripper_map = get_empty_gripper_map()\n"
                f"set_voxel_by_radius(gripper_map, {obj}.position, 1, 0)\n"
                f"ret_val = gripper_map\n# done")
    return "ret_val = 0\n# done"


def oracle_model(prefer: str | None = None) -> ScriptedLanguageModel:
    """The oracle coder; ``choose`` prefers ``prefer`` (the decision LMP's answer)."""
    from services.planner.decision import CONTENT_FREE_REQUESTS

    def score(prompt, option, request):
        # the preference belongs to the request: the decision's content-free baseline
        # ("User: N/A ...") must not see it, or calibration would cancel it
        if any(f"User: {q}\n" in prompt for q in CONTENT_FREE_REQUESTS):
            return 0.0
        return 5.0 if option.strip() == prefer else 0.0
    return ScriptedLanguageModel(oracle_code, score=score)
