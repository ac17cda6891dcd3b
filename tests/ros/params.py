"""rclpy's parameter client against a running node (what `ros2 param` does underneath).

    python params.py NODE [--timeout S] [--set NAME=VALUE ...] [--atomic]

Waits for the node's parameter services, lists every parameter, gets and describes them,
then sets each `--set` in turn (values are YAML scalars: 1, 1.5, true, text) and prints
one JSON object: {"names", "values", "descriptors", "sets": [{name, value, successful,
reason}], "after": values re-read after the sets}. With `--atomic` the sets go as one
set_parameters_atomically request. Exit status 2 when the services did not appear.
"""

import argparse
import json
import sys

import rclpy

from finish import finish, supervise
import yaml
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient


def wait(node, future, timeout):
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        raise TimeoutError("parameter service call timed out")
    return future.result()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("target")
    ap.add_argument("--timeout", type=float, default=30.0)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--atomic", action="store_true")
    a = ap.parse_args()

    rclpy.init()
    node = rclpy.create_node("owas_param_probe")
    client = AsyncParameterClient(node, a.target)
    if not client.wait_for_services(timeout_sec=a.timeout):
        print(f"parameter services of {a.target} did not appear", file=sys.stderr)
        finish(node, 2)

    names = list(wait(node, client.list_parameters(), a.timeout).result.names)
    values = wait(node, client.get_parameters(names), a.timeout).values
    descs = wait(node, client.describe_parameters(names), a.timeout).descriptors
    out = {
        "names": names,
        "values": {n: parameter_value_to_python(v) for n, v in zip(names, values)},
        "descriptors": {
            d.name: {
                "type": d.type,
                "description": d.description,
                "read_only": d.read_only,
                "additional_constraints": d.additional_constraints,
            }
            for d in descs
        },
        "sets": [],
    }
    params = []
    for s in a.set:
        name, text = s.split("=", 1)
        params.append(Parameter(name, value=yaml.safe_load(text)))
    if params and a.atomic:
        r = wait(node, client.set_parameters_atomically(params), a.timeout).result
        out["sets"].append(
            {"name": [p.name for p in params], "successful": r.successful, "reason": r.reason}
        )
    else:
        for p in params:
            r = wait(node, client.set_parameters([p]), a.timeout).results[0]
            out["sets"].append(
                {"name": p.name, "value": p.value, "successful": r.successful, "reason": r.reason}
            )
    after = wait(node, client.get_parameters(names), a.timeout).values
    out["after"] = {n: parameter_value_to_python(v) for n, v in zip(names, after)}
    print(json.dumps(out))
    finish(node, 0)


if __name__ == "__main__":
    supervise()
    sys.exit(main())
