import json

from click.testing import CliRunner

from groundstation.cli import main


def test_swarm_status_reports_every_simulated_drone():
    result = CliRunner().invoke(main, ["swarm", "status", "--sim", "3", "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert [r["name"] for r in rows] == ["cf1", "cf2", "cf3"]
    for r in rows:
        assert 3.0 < r["battery"] < 4.3
        assert r["position"][2] < 0.05  # on the floor
        assert r["link_quality"] == 100.0
        assert "Can be armed" in r["supervisor"]
