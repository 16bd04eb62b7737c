"""The HTTP edge: routes, dependencies (login, roles, CSRF), limits, errors, security headers.

Routes parse, authorize, call one service and answer; rules live in services, crud and domain.
"""
