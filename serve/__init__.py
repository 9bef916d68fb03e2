"""The VRD forecast service: exported ONNX graphs served over HTTP with onnxruntime on CPU (no torch).

``vrd serve --artifacts DIR`` or ``uvicorn serve.app:create_app --factory`` with ``VRD_ARTIFACTS=DIR``.
"""
