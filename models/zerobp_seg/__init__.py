"""The learned part-boundary network: depth in, where one part ends out.

Trained on procedural synth scenes only (`zerobp synth --procedural`), run
by the daemon through ONNX Runtime before the region growing of
`core/src/frame/segment.rs`, which cuts its links where the network sees a
boundary. `models/IO.md` (section "boundary network") is the contract.
"""
