"""Links into the replay viewer."""

from __future__ import annotations

from pydantic import (
    BaseModel,
    Field,
)


class ViewerLink(BaseModel):
    url: str = Field(description="open it in the browser: /viewer/?ticket=...&episode=N[&model=M]; the ticket "
                                 "is short-lived and signed, opening it sets the viewer cookie")
    expires_in_s: float
