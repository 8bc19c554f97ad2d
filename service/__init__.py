"""The HTTP layer: FastAPI app, routes, schemas, settings, render worker,
volume store and the viewer page.  Never imports moderngl: GPU work goes
through `voxlight.gpu.renderer.Renderer`, owned by the render thread."""
