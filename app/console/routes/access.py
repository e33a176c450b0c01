"""The operator's login (`/login`, `/logout`) and `/api/whoami`.
"""

from __future__ import annotations

import math
from typing import Any

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from app.console.api_models import AccessModel
from app.console.auth import COOKIE_NAME
from app.console.routes.context import ApiContext

_LOGIN_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>bevpf console: log in</title>
<style>body{font:15px system-ui,sans-serif;background:#0f172a;color:#e2e8f0;display:grid;place-items:center;
height:100vh;margin:0}form{display:flex;gap:8px}input,button{font:inherit;padding:6px 10px;border-radius:6px;
border:1px solid #334155;background:#1e293b;color:inherit}button{background:#0369a1}</style></head>
<body><form method="get" action="/login"><label for="token">Operator token</label>
<input id="token" name="token" type="password" autocomplete="current-password" autofocus required>
<button type="submit">Log in</button></form></body></html>
"""


def access_router(ctx: ApiContext) -> APIRouter:
    """``/login``, ``/logout`` and ``/api/whoami``."""
    session, policy, throttle = ctx.session, ctx.policy, ctx.login_throttle
    router = APIRouter()

    @router.get("/login", include_in_schema=False)
    def login(request: Request, token: str = Query("", max_length=512)) -> Response:
        """Check the operator token and keep it in an HttpOnly, SameSite=Strict cookie; then the page.
        Without a token: a small form asking for it."""
        if policy.token is None:
            return RedirectResponse("/", status_code=303)
        if not token:
            return HTMLResponse(_LOGIN_PAGE, headers={"Cache-Control": "no-store"})
        address = request.client.host if request.client is not None else "?"
        wait_s = throttle.retry_after_s(address)
        if wait_s > 0:
            raise HTTPException(429, detail=f"too many wrong tokens from {address}: try again in {math.ceil(wait_s)} s",
                                headers={"Retry-After": str(math.ceil(wait_s))})
        if not policy.token_matches(token):
            throttle.failed(address)
            raise HTTPException(403, detail="wrong operator token")
        throttle.succeeded(address)
        response = RedirectResponse("/", status_code=303)
        response.set_cookie(COOKIE_NAME, token, httponly=True, samesite="strict", path="/",
                            secure=request.url.scheme == "https")
        return response

    @router.get("/logout", include_in_schema=False)
    def logout() -> Response:
        response = RedirectResponse("/", status_code=303)
        response.delete_cookie(COOKIE_NAME, path="/")
        return response

    @router.get("/api/whoami", response_model=AccessModel, tags=["state"])
    def whoami(request: Request) -> dict[str, Any]:
        """Whether the caller may control the console (with its token or cookie) or only watch."""
        return {"operator": request.scope.get("bevpf.role") == "operator", "token_required": policy.token is not None,
                "private": policy.private, "live": session.live}

    return router
