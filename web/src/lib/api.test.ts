// fieldErrors names the rejected value; a request without an answer gets the console's own 503.
import { describe, expect, it } from "vitest";
import { fieldErrors, isNoAnswer } from "./api";

const item = (loc: (string | number)[], msg: string, input?: unknown) => ({ loc, msg, type: "x", input });

describe("fieldErrors", () => {
  it("puts the rejected value in front of a message that does not name it", () => {
    const f = fieldErrors({ detail: [item(["body", "reason"], "String should have at least 3 characters", "ab")] });
    expect(f).toEqual({ reason: "“ab”: String should have at least 3 characters" });
  });
  it("leaves a message that names the value as it is", () => {
    const msg = "height_m 172 m is out of range; allowed 0.5-2.3 m";
    expect(fieldErrors({ detail: [item(["body", "height_m"], msg, 172)] })).toEqual({ height_m: msg });
  });
  it("does not take a digit of a bound for the value", () => {
    const f = fieldErrors({ detail: [item(["query", "limit"], "Input should be less than or equal to 10", 1)] });
    expect(f["query.limit"]).toBe("1: Input should be less than or equal to 10");
  });
  it("does not take a letter or digit of what is allowed for the value", () => {
    const msg = "not valid; allowed: 3-32 characters: letters A-Z or a-z, digits, '.', '_' or '-', starting with a letter or digit";
    for (const code of ["a", "3", "-", "a b"]) {
      expect(fieldErrors({ detail: [item(["body", "code"], msg, code)] }).code).toBe(`“${code}”: ${msg}`);
    }
    const named = "t1_s=1 is not allowed; allowed 2 < t1_s <= 9 s";
    expect(fieldErrors({ detail: [item(["query", "t1_s"], named, 1)] })["query.t1_s"]).toBe(named);
  });
  it("says (empty) for an empty value and cuts a long one", () => {
    const f = fieldErrors({
      detail: [item(["body", "a"], "too short", ""), item(["body", "b"], "too long", "x".repeat(300))],
    });
    expect(f.a).toBe("(empty): too short");
    expect(f.b).toBe(`“${"x".repeat(40)}…”: too long`);
  });
  it("never shows a password, only its length", () => {
    const f = fieldErrors({ detail: [item(["body", "new_password"], "String should have at least 12 characters", "secret")] });
    expect(f.new_password).toBe("(6 characters): String should have at least 12 characters");
    expect(f.new_password).not.toContain("secret");
  });
  it("joins two problems of one field and keeps an item without input", () => {
    const f = fieldErrors({ detail: [item(["body", "x"], "first"), item(["body", "x"], "second")] });
    expect(f.x).toBe("first; second");
  });
});

describe("isNoAnswer", () => {
  it("is false for a server's answer and for none", () => {
    expect(isNoAnswer(new Response("{}", { status: 503 }))).toBe(false);
    expect(isNoAnswer(undefined)).toBe(false);
  });
});

describe("a request without an answer", () => {
  it("is answered with a 503 that says the connection is lost", async () => {
    const { vi } = await import("vitest");
    vi.resetModules();
    vi.stubGlobal("fetch", () => Promise.reject(new TypeError("Failed to fetch")));
    vi.stubGlobal("sessionStorage", { getItem: () => null, setItem: () => undefined, removeItem: () => undefined });
    try {
      const mod = await import("./api");
      const r = await mod.api.GET("/api/v1/auth/me", { baseUrl: "http://127.0.0.1:9/" });
      expect(r.response.status).toBe(503);
      expect(mod.isNoAnswer(r.response)).toBe(true);
      expect(mod.errorText(r.error)).toBe(mod.NO_ANSWER_TEXT);
    } finally {
      vi.unstubAllGlobals();
    }
  });
});
