"""Validation of a stage with ``pxr.UsdValidation`` (usd-core ships no usdchecker any more)."""

from __future__ import annotations

from dataclasses import dataclass

from pxr import Usd, UsdValidation


@dataclass(frozen=True)
class Finding:
    severity: str  # "error", "warning" or "info"
    validator: str
    message: str
    where: str

    def __str__(self) -> str:
        return f"{self.severity}: [{self.validator}] {self.where}: {self.message}"


_SEVERITY = {UsdValidation.ValidationErrorType.Error: "error",
             UsdValidation.ValidationErrorType.Warn: "warning",
             UsdValidation.ValidationErrorType.Info: "info"}


def validate_stage(stage: Usd.Stage) -> list[Finding]:
    """Run every registered validator (stage, layer and prim level, physics included)."""
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    found = []
    for e in errors:
        if e.HasNoError():
            continue
        sites = [s for s in e.GetSites() if s.IsValid()]
        where = ""
        if sites:
            s = sites[0]
            where = str(s.GetProperty().GetPath() if s.IsProperty() else s.GetPrim().GetPath() if s.IsPrim()
                        else s.GetLayer().identifier if s.GetLayer() else "")
        validator = e.GetValidator()
        name = str(validator.GetMetadata().name) if validator else str(e.GetName())
        message = " ".join(e.GetMessage().split())
        severity = _SEVERITY.get(e.GetType(), "info")
        if severity == "error" and _unknown_mtlx_node(name, message):
            severity = "info"  # a MaterialX node this install cannot know, not a broken stage
        found.append(Finding(severity, name, message, where))
    found.sort(key=lambda f: ({"error": 0, "warning": 1, "info": 2}[f.severity], f.validator, f.where))
    return found


def _unknown_mtlx_node(validator: str, message: str) -> bool:
    """A MaterialX ``ND_*`` shader id reported unknown because this USD build has no MaterialX
    shader registry plugin (usd-core has none); hosts with MaterialX know these nodes."""
    if validator != "usdShadeValidators:ShaderSdrCompliance" or "shaderId 'ND_" not in message:
        return False
    from pxr import Sdr

    return not Sdr.Registry().GetShaderNodeByIdentifier("ND_mix_color3")
