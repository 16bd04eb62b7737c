// A message that outlives one page change: what a save did ("stored as version 3"), shown once
// by the page the editor goes to.
class Flash {
  text = $state<string | null>(null);
  /** The message, once: it is cleared when read. */
  take(): string | null {
    const t = this.text;
    this.text = null;
    return t;
  }
}

export const flash = new Flash();
