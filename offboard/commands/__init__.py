"""One module per `offboard` subcommand. Each defines `add_parser(subparsers)` and `run(args) -> int`."""

# name -> module; the CLI imports a module only when its subcommand runs (or for --help).
COMMANDS = {
    "design": "offboard.commands.design",
    "reproduce": "offboard.commands.reproduce",
    "sim": "offboard.commands.sim",
    "fly": "offboard.commands.fly",
    "demo": "offboard.commands.demo",
    "plot": "offboard.commands.plot",
    "montecarlo": "offboard.commands.montecarlo",
    "tune": "offboard.commands.tune",
    "netem": "offboard.commands.netem",
    "identify": "offboard.commands.identify",
    "calibrate": "offboard.commands.calibrate",
}
