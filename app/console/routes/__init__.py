"""The console API's routers, one per job; `app.console.api.create_app` assembles them on one `ApiContext`."""
