"""``ros2 param dump`` then ``ros2 param load`` against the running nodes: a clean round trip.

ros2cli does not install here, so the test does what its Jazzy verbs do, with rclpy's own
parameter services and client (ros2param/verb/dump.py and ros2param/api/__init__.py):

- dump: ``list_parameters`` (no prefix, every depth), ``get_parameters`` of the sorted names,
  nested by ``.`` into ``{full node name: {ros__parameters: ...}}``, ``yaml.dump`` with
  ``default_flow_style=False``;
- load: ``AsyncParameterClient.load_parameter_file`` (rclpy's ``parameter_dict_from_yaml_file``:
  each value through ``str()`` and YAML again, then one ``SetParameters`` request with all of
  them, which the node's parameter service sets one by one); ``load`` prints "Set parameter X
  failed" for every unsuccessful result, so a clean round trip is every result successful.
"""

import pytest
import yaml
from graph_harness import Graph
from rcl_interfaces.srv import (
    DescribeParameters,
    GetParameters,
    ListParameters,
    SetParameters,
)
from rclpy.parameter import (
    PARAMETER_SEPARATOR_STRING,
    Parameter,
    parameter_dict_from_yaml_file,
    parameter_value_to_python,
)
from rclpy.parameter_client import AsyncParameterClient

NODES = ("plant_sim", "sensors", "controller", "actuators")


@pytest.fixture(scope="module")
def graph(rtp1_config):
    g = Graph(rtp1_config)
    try:
        g.run_samples(200)
        yield g
    finally:
        g.close()


def _insert(tree: dict, name: str, value) -> None:
    head, _, rest = name.partition(PARAMETER_SEPARATOR_STRING)
    if rest:
        _insert(tree.setdefault(head, {}), rest, value)
    else:
        tree[name] = value


def dump(graph: Graph, node: str) -> str:
    """What ``ros2 param dump NODE`` prints."""
    full_name = f"/{graph.namespace}/{node}"
    names = sorted(graph.call(graph.probe.create_client(
        ListParameters, f"{full_name}/list_parameters"), ListParameters.Request()).result.names)
    values = graph.call(graph.probe.create_client(
        GetParameters, f"{full_name}/get_parameters"), GetParameters.Request(names=names)).values
    tree: dict = {}
    for name, value in zip(names, values):
        _insert(tree, name, parameter_value_to_python(value))
    return yaml.dump({full_name: {"ros__parameters": tree}}, default_flow_style=False)


def load(graph: Graph, node: str, path) -> list[tuple[str, bool, str]]:
    """What ``ros2 param load NODE FILE`` does: (name, successful, reason) per parameter."""
    client = AsyncParameterClient(graph.probe, f"/{graph.namespace}/{node}")
    graph.run_until(client.services_are_ready, 10)
    future = client.load_parameter_file(str(path), False)
    names = list(parameter_dict_from_yaml_file(str(path), False))
    graph.run_until(future.done, 30)
    results = future.result().results
    assert len(results) == len(names)
    return [(name, r.successful, r.reason) for name, r in zip(names, results)]


def _call_set(graph: Graph, node: str, **values):
    client = graph.probe.create_client(SetParameters,
                                       f"/{graph.namespace}/{node}/set_parameters")
    request = SetParameters.Request(parameters=[
        Parameter(name, value=value).to_parameter_msg() for name, value in values.items()])
    return graph.call(client, request).results


@pytest.mark.parametrize("node", NODES)
def test_dump_then_load_is_clean_and_changes_nothing(graph, node, tmp_path):
    text = dump(graph, node)
    path = tmp_path / f"{node}.yaml"
    path.write_text(text)
    results = load(graph, node, path)
    failed = [(name, reason) for name, ok, reason in results if not ok]
    assert not failed, f"ros2 param load would print {len(failed)} failures: {failed[:5]}"
    assert len(results) > 20  # the table's parameters are in the dump, not left out
    read_only = [name for name, _, reason in results if reason.startswith("unchanged")]
    assert any(name.startswith("table.") for name in read_only)  # accepted, unchanged
    graph.run_samples(200)
    assert dump(graph, node) == text, "the round trip changed a value"
    q = graph.truth.array()[-200:, :3]
    assert abs(q).max() < 5e-6, "the table levitated through the load"


def test_read_only_parameters_still_say_so_and_refuse_a_new_value(graph):
    full_name = f"/{graph.namespace}/controller"
    described = graph.call(graph.probe.create_client(
        DescribeParameters, f"{full_name}/describe_parameters"),
        DescribeParameters.Request(names=["max_missed_samples", "table.name", "t_sigma"]))
    max_missed, table_name, t_sigma = described.descriptors
    assert max_missed.read_only and table_name.read_only and not t_sigma.read_only
    current = graph.get_controller_parameter("max_missed_samples")
    same, other = _call_set(graph, "controller", max_missed_samples=current)[0], \
        _call_set(graph, "controller", max_missed_samples=current + 1)[0]
    assert same.successful and "unchanged" in same.reason
    assert not other.successful
    assert "read-only" in other.reason and "start-up" in other.reason and str(current) in other.reason
    assert graph.get_controller_parameter("max_missed_samples") == current


def test_numbers_as_text_are_numbers_where_a_double_is_meant(graph):
    """``ros2 param set /amb/controller t_sigma 5e-3`` sends the string '5e-3' (YAML 1.1 reads
    no float without a dot); a list of such numbers comes as a string array."""
    before = graph.get_controller_parameter("t_sigma")
    try:
        result = graph.set_controller_parameters(t_sigma="5e-3")[0]
        assert result.successful, result.reason
        assert graph.get_controller_parameter("t_sigma") == 5e-3
        result = graph.set_controller_parameters(t_sigma=["6e-3"] * 5)[0]
        assert result.successful, result.reason
        assert list(graph.get_controller_parameter("t_sigma")) == [6e-3] * 5
        assert not graph.set_controller_parameters(t_sigma="fast")[0].successful
        assert not graph.set_controller_parameters(t_sigma="1e-9")[0].successful  # range
    finally:
        graph.set_controller_parameters(t_sigma=before)
