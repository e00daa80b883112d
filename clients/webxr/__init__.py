"""The WebXR headset client: a page served to the headset's browser (web_assets/webxr/) streams hand joints or
controller poses over a WebSocket to the shim, which turns them into `HandSample`s (clients/sources/webxr.py).

Modules: `joints` (the 25 XRHand joints), `hand` (finger flexion, thumb abduction, pinch from joint positions),
`smoothing` (first-order low-pass with a stated lag), `gesture` (engage / disengage), `messages` (the page <-> shim
JSON protocol), `certs` (the self-signed certificate), `server` (HTTPS + WebSocket), `synthetic` (hands for tests).
"""
