"""The whole system under faults: a real server, real clients and real links between them, with faults injected.

It sits above every other package (it drives `teleserver` with `clients`), so none of them imports it:
`harness` (the rig, the moving operator, Metrics and the shared checks) and `faults` (the scenarios, run as a
report by benchmarks/faults.py and as tests by tests/test_faults_scenarios.py).
"""
