"""``casog bridge``: run deliveries through the platform's policy endpoint (the simulator or a robot)."""

from __future__ import annotations

import math

import typer


def register(app: typer.Typer) -> None:
    app.command("bridge")(bridge)


def bridge(
    url: str = typer.Option("http://127.0.0.1:8000", "--url", help="the service's base URL"),
    token: str | None = typer.Option(None, "--token", envvar="CASOG_TOKEN", help="API token with the `robot` scope"),
    n: int = typer.Option(1, "--n", min=1, help="deliveries to run, one after another"),
    seed: int = typer.Option(0, "--seed", help="simulator: delivery k starts from seed + k"),
    phantom: str = typer.Option("default", "--phantom", help="phantom id sent to the server; simulator: 'default' "
                                "or a phantom .json file (its id is sent)"),
    max_steps: int = typer.Option(200, "--max-steps", min=1, help="actions per delivery before it is closed as "
                                  "truncated"),
    driver: str | None = typer.Option(None, "--driver", help="module:Class of a real robot's RobotDriver (see "
                                      "docs/bridge-contract.md); default: the simulator"),
    robot: str | None = typer.Option(None, "--robot", help="robot name recorded with each delivery"),
    target: str | None = typer.Option(None, "--target", help="X,Y: where the deliveries go, a point on the phantom "
                                      "(px; default: its own target)"),
    timeout: float = typer.Option(10.0, "--timeout", help="seconds to wait for each HTTP answer"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
) -> None:
    """Run N deliveries through the deployed policy: every 0.5 s step posts the camera frame and the
    motor torque to /api/v1/policy, executes the answered action, and stops on the server's safety flag.

    By default the simulator stands in for the robot. Each delivery is stored on the platform as an
    autonomous episode (GET /api/v1/episodes?kind=autonomous) with its TD errors once computed.
    Ctrl-C stops the robot and closes the running delivery as `aborted`.
    """
    from casog.bridge import (
        BridgeDelivery,
        BridgeError,
        SimulatedRobot,
        Summary,
        connect,
        drive_deliveries,
        load_driver,
    )

    try:
        goal = None if target is None else _point(target)
        if driver is None:
            robot_driver = SimulatedRobot(phantom, seed=seed, target=goal)
            phantom_id = robot_driver.phantom_id
            robot = robot or "casog simulator"
        else:
            robot_driver = load_driver(driver)
            phantom_id = phantom
    except (ValueError, TypeError, ImportError, OSError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    done: list[BridgeDelivery] = []
    try:
        with connect(url, token, timeout) as client:
            drive_deliveries(client, robot_driver, n, phantom_id, max_steps, robot, progress=not quiet, done=done,
                             target=goal)
    except BridgeError as e:
        typer.echo(f"error: {e}", err=True)
        _partial(done)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        typer.echo("interrupted: the robot was stopped and the delivery closed as `aborted`", err=True)
        _partial(done)
        raise typer.Exit(130) from None
    finally:
        robot_driver.close()
    typer.echo(Summary(done).text())


def _partial(done: list) -> None:
    from casog.bridge import Summary

    if done:
        typer.echo(f"before that: {Summary(done).text()}", err=True)


def _point(text: str) -> tuple[float, float]:
    """``"X,Y"`` -> (x, y); a ``ValueError`` naming the option otherwise."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        x = y = math.nan
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"--target must be X,Y (two finite numbers, pixels), not {text!r}")
    return x, y
