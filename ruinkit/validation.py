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
        found.append(Finding(_SEVERITY.get(e.GetType(), "info"), name, " ".join(e.GetMessage().split()), where))
    found.sort(key=lambda f: ({"error": 0, "warning": 1, "info": 2}[f.severity], f.validator, f.where))
    return found
