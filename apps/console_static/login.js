// The console's login form (apps/console_auth.py): POST the token, then load the console with its cookie.
const form = document.getElementById("login-form");
const error = document.getElementById("login-error");

form.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  error.textContent = "";
  const token = document.getElementById("token").value;
  try {
    const reply = await fetch("/api/login", {
      method: "POST",
      headers: { "Content-Type": "application/json", "X-Bilivla-Console": "1" },
      body: JSON.stringify({ token }),
    });
    const body = await reply.json();
    if (reply.ok && body.ok) {
      location.replace("/");
      return;
    }
    error.textContent = `Not logged in: ${body.error || `HTTP ${reply.status}`}.`;
  } catch (err) {
    error.textContent = `Not logged in: the console service does not answer (${err.message}).`;
  }
  document.getElementById("token").select();
});
