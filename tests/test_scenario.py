import numpy as np
import pytest

from safecbf import CosineLeader, Scenario, ScenarioError
from safecbf.model.scenarios import FIG4_PROVENANCE, FIGURES, PROVENANCE, paper, ring

RING5 = ring(5).adjacency.toarray()


def test_paper_scenarios_validate_and_carry_provenance():
    for name in FIGURES:
        sc = paper(name)
        assert sc.n_agents == 5
        assert set(sc.provenance.values()) <= {"paper", "reconstructed"}
        assert sc.provenance == (PROVENANCE | FIG4_PROVENANCE if name == "fig4" else PROVENANCE)
    assert np.array_equal(paper("fig6").p, [2, 3, 2, 4, 2])
    assert np.all(paper("fig5").p == 5)


def test_scalars_broadcast_and_arrays_are_read_only(fig3):
    assert fig3.v.shape == (5,) and np.all(fig3.v == 2.5)
    with pytest.raises(ValueError):
        fig3.p[0] = 10.0


def test_replace_revalidates(fig3):
    assert fig3.replace(v=3.0).v[2] == 3.0
    with pytest.raises(ScenarioError, match=r"v\[2\] \(agent 3 \(index 2\)\) = -1, expected > 0"):
        fig3.replace(v=[2.5, 2.5, -1.0, 2.5, 2.5])
    with pytest.raises(ScenarioError, match="unknown Scenario field"):
        fig3.replace(velocity=1.0)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"adjacency": np.triu(np.ones((5, 5)), 1)}, "not symmetric.*agent 1"),
        ({"adjacency": np.zeros((5, 5))}, "disconnected"),
        ({"adjacency": np.ones((5, 5))}, r"adjacency\[0, 0\] = 1, expected 0"),
        ({"adjacency": -RING5}, r"adjacency\[0, 1\] = -1 between agent 1"),
        ({"adjacency": ring(4).adjacency}, "adjacency is 4x4 but leader_weights has 5 entries"),
        ({"leader_weights": np.zeros(5)}, "no agent sees the leader"),
        ({"q": [7.5, 9.75, -9, 8.25, 13.5]}, r"q\[2\] \(agent 3 \(index 2\)\) = -9"),
        ({"p": np.ones(4)}, "adjacency is 5x5 but p has 4 entries"),
        ({"alpha": [1.0, 0.39, 2.0, 0.46, 0.49]}, "agent 3.*alpha \\+ beta = 2 is not below"),
        ({"x1_0": [-1.8, -1.4, -3.5, -0.6, -0.2]}, r"x1_0\[2\] \(agent 3 \(index 2\)\) = -3.5"),
        ({"x2_0": [2.4, 0, 0, 0, 0]}, r"x1_0\[0\].*h_r_plus\(0\) > 0"),
        ({"x2_0": [0, 0, 0, 2.6, 0]}, r"x2_0\[3\].*\|x2\| < v"),
        ({"k2": 0.5}, "k2 = 0.5 is below the leader's peak speed 0.8"),
        ({"dt": 0.0}, "dt = 0.0, expected a finite number > 0"),
        ({"dt": -1e-3}, "dt = -0.001"),
        ({"dt": 100.0}, "dt = 100 is larger than T = 50"),
        ({"alpha": [1.0, np.nan, 0.7, 0.4, 0.4]}, r"alpha\[1\] \(agent 2 \(index 1\)\) is nan"),
        ({"k1": np.nan}, "k1 = nan"),
        ({"rho": (1, 1, 1)}, "rho has 3 entries"),
        ({"leader": lambda t: (np.full(np.shape(t), np.nan), np.zeros(np.shape(t)))},
         "leader.*nan"),
        ({"true_mass": [1, 1, 0, 1, 1]}, r"true_mass\[2\].*expected > 0"),
    ],
)
def test_bad_input_names_the_value(fig3, changes, match):
    with pytest.raises(ScenarioError, match=match) as info:
        fig3.replace(**changes)
    assert isinstance(info.value, ValueError)


def test_error_records_agent_and_parameter(fig3):
    with pytest.raises(ScenarioError) as info:
        fig3.replace(p=[3, 3, 3, -3, 3])
    assert info.value.parameter == "p" and info.value.agent == 3


def test_sparse_ring_at_scale():
    sc = ring(10_000, T=0.01)
    assert sc.n_agents == 10_000 and sc.laplacian.nnz == 30_000


def test_to_dict_is_json(fig3):
    import json

    d = json.loads(json.dumps(fig3.to_dict()))
    assert d["edges"][0] == [0, 1, 1.0] and len(d["edges"]) == 5
    assert d["leader"] == "CosineLeader(amplitude=4.0, omega=0.2)"


def test_custom_scenario_from_scratch():
    sc = Scenario(adjacency=[[0, 1], [1, 0]], leader_weights=[1, 0], p=2, v=1, q=1, g=1,
                  alpha=0.1, beta=0, leader=CosineLeader(1.0, 0.5), x1_0=[0, 0.5], x2_0=0,
                  T=5)
    assert sc.n_steps == 5000 and np.allclose(sc.gamma, 0.9)


def test_graph_components_agree_with_scipy_on_either_side_of_the_search_limit():
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    from safecbf.model.scenario import SEARCH_MAX_AGENTS, graph_components

    rng = np.random.default_rng(7)
    sizes = (1, 2, 7, 60, SEARCH_MAX_AGENTS, SEARCH_MAX_AGENTS + 1)
    for n in sizes:
        for edges in (0, n // 2, n, 3 * n):  # from all apart to mostly joined
            i, j = rng.integers(0, n, edges), rng.integers(0, n, edges)
            keep = i != j
            a = sp.coo_array((np.ones(keep.sum()), (i[keep], j[keep])), shape=(n, n))
            adj = sp.csr_array(((a + a.T) > 0).astype(float))
            count, labels = graph_components(adj)
            expected_count, expected = connected_components(adj, directed=False)
            assert count == expected_count, (n, edges)
            # the same partition: each label of one maps to exactly one of the other
            pairs = set(zip(labels.tolist(), expected.tolist(), strict=True))
            assert len(pairs) == count, (n, edges)


def test_a_small_run_does_not_import_scipy_csgraph():
    import subprocess
    import sys

    code = ("import sys\nfrom safecbf import simulate\n"
            "from safecbf.model.scenarios import paper, ring\n"
            "ring(100)\nsimulate(paper('fig3'), 'qp2', steps=10).summary()\n"
            "print(sorted({'scipy.sparse.csgraph', 'scipy.sparse.linalg'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"  # their import costs every new process about 0.1-0.2 s
